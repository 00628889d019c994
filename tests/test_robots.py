"""Any cable robot (issue 23): every shipped robot file, parametrized.

Jacobians, simulate -> estimate round trips, fault detection, calibration of length offsets,
the observability bound, the tension distribution, the plain-anchor model, the robot file's
refusals and ``cablepose robot check``.
"""

from __future__ import annotations

import glob
import os
import tomllib
from pathlib import Path

import gtsam
import numpy as np
import pytest
from test_factors import check_factor_jacobians

from cablepose.errors import OptionError, RobotFileError
from cablepose.factors import CableLengthFactor, SwivelAngleFactor, sample_factor
from cablepose.models.measurements import PoseModelCache, predict, robot_sensor_letters, sensor_mask
from cablepose.models.observability import observability
from cablepose.models.robot import default_robot_path, load_robot, robot_from_dict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy
from cablepose.models.tensions import distribute_tensions
from cablepose.sim.errors import load_errors, shipped_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.statics import equilibrium_residual, gravity_wrench, solve_statics, wrench_matrix
from cablepose.sim.trajectories import Trajectory, robot_controlled, workspace_raster
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.dk import solve_trajectory
from cablepose.solvers.plausibility import OUTSIDE_WORKSPACE, plausibility_codes, workspace_box
from cablepose.solvers.termination import SUCCESS, paper_setting, set_b

ROBOT_DIR = default_robot_path().parent
ROBOT_FILES = sorted(glob.glob(str(ROBOT_DIR / "*.toml")))
IDS = [Path(f).stem for f in ROBOT_FILES]
#: Sensor sets that determine every pose of each robot (what the observability tool reports:
#: ``cablepose robot check``); the others are asserted to be reported, never wrong.
OBSERVABLE = {
    "irma_4cable": ("li", "sli"), "irma_4cable_si_design": ("li", "sli"), "three_cable_swivel": ("li", "sli"),
    "nist_robocrane_6cable": ("l", "li"), "cogiro_8cable": ("l", "li", "sl", "sli"), "ipanema1_8cable": ("li",),
}
SOLVED = [s.value for s in SUCCESS]
#: Robots whose every length offset the 150-row test raster determines (calibrate's 5 mm
#: marginal-std limit). The RoboCrane's (level platform) have marginal std 1.6-2.3 cm and the
#: 3-cable robot's two of three: calibrate must report them undetermined.
LENGTH_OFFSETS_DETERMINED = {"irma_4cable", "irma_4cable_si_design", "cogiro_8cable", "ipanema1_8cable"}
#: Robots whose readings cannot tell a spike on l1 from an error of another channel (sensors sli,
#: 9 channels: removing l1 or roll leaves an equally consistent row, poses 10 cm apart): the
#: per-sample gate must then refuse the spike rows (flag ``inconsistent``), never solve them wrong.
L1_SPIKE_AMBIGUOUS = {"three_cable_swivel"}


def test_every_shipped_robot_is_tested():
    assert len(ROBOT_FILES) >= 6 and set(IDS) == set(OBSERVABLE)


@pytest.fixture(scope="module", params=ROBOT_FILES, ids=IDS)
def case(request):
    """A robot and a short noisy quasi-static raster inside its workspace (Table 3-style noise)."""
    robot = load_robot(request.param)
    tr = workspace_raster(robot, rate_hz=2.0, speed_mps=0.05)
    tr = Trajectory(tr.t[:150], tr.controlled[:150], tr.description)
    sim = simulate(robot, tr, load_errors(robot, shipped_errors("table3_gaussian")), seed=3)
    return Path(request.param).stem, robot, sim


# ---------------------------------------------------------------- files and models


@pytest.mark.parametrize("path", ROBOT_FILES, ids=IDS)
def test_new_robot_files_state_their_provenance(path):
    text = Path(path).read_text()
    header = text.split("\nname")[0]
    if "irma_4cable" not in path:  # the prototype's files predate issue 23
        assert "Units: SI" in header
        assert "Source:" in header and "licen" in header.lower() and "Assumed" in header
        robot = load_robot(path)
        if not robot.swivel_cables.all() or "cogiro" in path:
            assert "no pulley" in header  # the source's lack of pulley frames is stated


def test_shipped_robots_cover_the_issue():
    robots = [load_robot(f) for f in ROBOT_FILES]
    kinds = {(r.n_cables, r.configuration, r.has_swivels) for r in robots}
    assert (3, "suspended", True) in kinds
    assert any(r.n_cables == 6 and r.suspended for r in robots)
    assert any(r.n_cables == 8 and r.suspended for r in robots)
    assert any(r.n_cables == 8 and r.configuration == "fully_constrained" for r in robots)
    assert any(not r.has_swivels for r in robots)


def test_anchor_length_is_the_straight_distance_check_value():
    robot = load_robot(ROBOT_DIR / "nist_robocrane_6cable.toml")
    h = predict(robot, np.eye(3), np.array([0.0, 0.0, 1.5])).h[0]
    # cable 1: exit (-3, -1.7321, 3), attachment (0, -0.866, 0) at p = (0, 0, 1.5): |(3, 0.8661, -1.5)|
    assert h[0] == pytest.approx(np.sqrt(3.0**2 + 0.8661**2 + 1.5**2), abs=1e-12)
    assert h[0] == pytest.approx(3.4641203, abs=1e-6)


def test_no_swivel_sensor_without_pulleys():
    robot = load_robot(ROBOT_DIR / "ipanema1_8cable.toml")
    assert robot_sensor_letters(robot) == "li"
    assert not sensor_mask(robot, "li")[robot.channel_slices()["s"]].any()
    with pytest.raises(OptionError, match="IPAnema 1.*no swivel pulleys"):
        sensor_mask(robot, "sli")
    with pytest.raises(ValueError, match="plain anchor"):
        SwivelAngleFactor(1, robot, 0, 0.1)


@pytest.mark.parametrize("path", ROBOT_FILES, ids=IDS)
def test_jacobians_match_numerical_derivatives_through_retract(path):
    robot = load_robot(path)
    rng = np.random.default_rng(4)
    tr = workspace_raster(robot, rate_hz=0.2, speed_mps=0.05)
    st = solve_statics(robot, robot_controlled(robot, tr.controlled[::7][:4]))
    assert st.converged.all()
    worst = 0.0
    for x in st.xyz_rpy:
        x = x + rng.normal(0, [0.02, 0.02, 0.02, 0.03, 0.03, 0.03])
        T = pose_from_xyz_rpy(x)
        h = predict(robot, T.rotation().matrix(), T.translation()).h[0]
        z = h + rng.normal(0, 1, h.size) * robot.channel_std
        z[~sensor_mask(robot, robot_sensor_letters(robot))] = np.nan
        cache = PoseModelCache(robot)
        values = gtsam.Values()
        values.insert(1, T)
        factors = [sample_factor(1, robot, z, cache)]
        factors += [CableLengthFactor(1, robot, i, z[i], cache=cache) for i in range(robot.n_cables)]
        factors += [SwivelAngleFactor(1, robot, i, z[robot.n_cables + i], cache=cache)
                    for i in np.flatnonzero(robot.swivel_cables)]
        for f in factors:
            worst = max(worst, check_factor_jacobians(f, values))
    assert worst < 1e-6, worst


# ---------------------------------------------------------------- statics and simulation


def test_simulated_statics_balance_gravity_inside_the_limits(case):
    name, robot, sim = case
    assert sim.statics.in_workspace(robot).all()
    res = equilibrium_residual(robot, sim.truth, sim.tensions_n)
    assert np.abs(res).max() < 1e-6 * robot.mass_kg * 9.81
    assert plausibility_codes(robot, sim.truth).max() == 0


@pytest.mark.parametrize("name", ["cogiro_8cable", "ipanema1_8cable"])
def test_tension_distribution_inside_limits(name):
    robot = load_robot(ROBOT_DIR / f"{name}.toml")
    box = workspace_box(robot)
    rng = np.random.default_rng(1)
    c, half = box.mean(axis=0), 0.25 * (box[1] - box[0])
    P = c + rng.uniform(-1, 1, (200, 3)) * half
    R = np.broadcast_to(np.eye(3), (200, 3, 3))
    W, _ = wrench_matrix(robot, R, P)
    wg = gravity_wrench(robot, R)
    tau, feasible = distribute_tensions(W, -wg, robot.tension_min_n, robot.tension_max_n)
    assert feasible.mean() > 0.95
    f = feasible
    assert np.abs(np.einsum("nij,nj->ni", W[f], tau[f]) + wg[f]).max() < 1e-6
    assert (tau[f] >= robot.tension_min_n - 1e-6).all() and (tau[f] <= robot.tension_max_n + 1e-6).all()
    # the closed form alone (no limit handling) leaves the limits somewhere: the improved step is used
    mid = 0.5 * (robot.tension_min_n + robot.tension_max_n)
    plain = mid + (np.linalg.pinv(W) @ (-wg - W @ np.full(robot.n_cables, mid))[..., None])[..., 0]
    if name == "cogiro_8cable":
        assert (plain < robot.tension_min_n).any(axis=1).mean() > 0.02


def test_fully_constrained_plausibility_uses_the_frame_not_gravity():
    robot = load_robot(ROBOT_DIR / "ipanema1_8cable.toml")
    X = np.array([[0.0, 0.0, 1.0, 0, 0, 0], [0.0, 0.0, 0.1, 0, 0, 0], [0.0, 0.0, 2.5, 0, 0, 0]])
    codes = plausibility_codes(robot, X)
    assert codes[0] == 0 and codes[1] == 0  # low in the frame: fine for a fully constrained robot
    assert codes[2] & OUTSIDE_WORKSPACE


# ---------------------------------------------------------------- estimation round trips


@pytest.mark.parametrize("mode", ["dk", "batch"])
def test_round_trip_every_sensor_set(case, mode):
    name, robot, sim = case
    term = set_b(robot, 3.0)  # the estimate command's default (Alg. 2, 3 sigma, std limits)
    letters = robot_sensor_letters(robot)
    sets = [s for s in ("l", "li", "sl", "sli") if set(s) <= set(letters)]
    for s in sets:
        if mode == "dk":
            res = solve_trajectory(robot, sim.measurements, term, sensors=s)
        else:
            res = solve_batch(robot, sim.measurements, term, sensors=s)
        status = np.asarray([getattr(v, "value", v) for v in res.status])
        ok = np.isin(status, SOLVED)
        X = np.asarray(res.xyz_rpy)
        ep = np.linalg.norm(X[:, :3] - sim.truth[:, :3], axis=1)
        Rd = np.einsum("nji,njk->nik", rotation_from_rpy(X[:, 3:]), rotation_from_rpy(sim.truth[:, 3:]))
        eo = np.degrees(np.arccos(np.clip((np.trace(Rd, axis1=1, axis2=2) - 1) / 2, -1, 1)))
        assert (ep[ok] < 0.05).all() and (eo[ok] < 5).all(), (name, s, ep[ok].max(), eo[ok].max())
        if s in OBSERVABLE[name]:
            assert ok.mean() >= 0.99, (name, s, dict(zip(*np.unique(status, return_counts=True))))
            crb = observability(robot, sim.truth, s).position_bound_m
            assert ep[ok].mean() <= 1.2 * np.mean(crb), (name, s, ep[ok].mean(), np.mean(crb))
        else:  # too few or too weak channels: reported, never a confident wrong answer
            assert ok.mean() < 0.5 or s in OBSERVABLE[name]


def test_observability_bound_matches_monte_carlo(case):
    """The CRB (J^T Q^-1 J)^-1 is the covariance DK reaches: 300 noise draws at one pose."""
    name, robot, sim = case
    s = OBSERVABLE[name][-1]
    x = sim.truth[len(sim) // 2]
    rng = np.random.default_rng(8)
    h = predict(robot, rotation_from_rpy(x[3:]), x[:3]).h[0]
    Z = h + rng.normal(0, 1, (300, h.size)) * robot.channel_std
    res = solve_batch(robot, Z, paper_setting("A", robot), sensors=s, initial=np.tile(x, (300, 1)))
    dp = np.asarray(res.xyz_rpy)[:, :3] - x[:3]
    rms = np.sqrt(np.mean(np.sum(dp**2, axis=1)))
    bound = observability(robot, x[None], s).position_bound_m[0]
    assert 0.8 < rms / bound < 1.2, (name, rms, bound)


# ---------------------------------------------------------------- faults and calibration


def test_fault_detection_flags_a_frozen_length_and_the_gate_drops_a_spike(case):
    from cablepose.solvers.faults import detect_channel_faults

    name, robot, sim = case
    Z = sim.measurements.copy()
    Z[60:110, 1] = Z[60, 1]  # l2 frozen for 50 rows while the platform moves
    s = OBSERVABLE[name][-1]
    X = np.asarray(solve_batch(robot, Z, set_b(robot, 3.0), sensors=s).xyz_rpy)
    rep = detect_channel_faults(robot, sim.t, Z, xyz_rpy=X, sensors=s)
    assert rep.frozen[62:110, 1].mean() > 0.9 and rep.frozen[:60, 1].sum() == 0
    assert rep.mask[:, [c for c in range(robot.n_cables) if c != 1]].mean() < 0.02
    Zs = sim.measurements.copy()
    Zs[5::10, 0] += 0.10  # 10 cm spikes on l1 (from row 5: see the issue-23 report on a spike in row 0)
    s = "sli" if robot.has_swivels else "li"
    for run in (solve_batch(robot, Zs, set_b(robot, 3.0), sensors=s),
                solve_trajectory(robot, Zs, set_b(robot, 3.0), sensors=s, t=sim.t)):
        ok = np.isin(np.asarray([getattr(v, "value", v) for v in run.status]), SOLVED)
        X = np.asarray(run.xyz_rpy)
        ep = np.linalg.norm(X[:, :3] - sim.truth[:, :3], axis=1)
        dR = rotation_from_rpy(X[ok, 3:]).transpose(0, 2, 1) @ rotation_from_rpy(sim.truth[ok, 3:])
        er = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
        assert (ep[ok] < 0.05).all() and (er < np.deg2rad(5.0)).all(), (name, ep[ok].max(), np.rad2deg(er.max()))
        if name in L1_SPIKE_AMBIGUOUS:  # refused, not solved: status poorly_determined, flag inconsistent
            refused = np.array(["inconsistent" in str(f).split(";") for f in run.flags])
            assert refused[5::10].mean() >= 0.9 and not ok[5::10].any()
            assert ok.sum() >= 0.85 * len(ok)  # the clean rows stay solved
        else:
            assert ok[5::10].mean() >= 0.9


def test_calibration_recovers_length_offsets(case):
    from cablepose.calibration import calibrate

    name, robot, sim = case
    n = robot.n_cables
    off = np.linspace(-0.02, 0.02, n)
    Z = sim.measurements.copy()
    Z[:, :n] += off
    s = OBSERVABLE[name][-1]
    cal = calibrate(robot, sim.t, Z, sensors=s, groups="lengths").calibration
    got, std, est = cal.group("lengths"), cal.std[:n], cal.estimated[:n]
    # an offset the data do not determine is reported so and left at the prior: never a guess
    assert np.all(got[~est] == cal.prior_value[:n][~est])
    if name in LENGTH_OFFSETS_DETERMINED:
        assert est.all(), (name, est)
    z = np.abs(got - off)[est] / std[est]
    assert z.size == 0 or (z.max() < 4 and np.abs(got - off)[est].max() < 0.01), (name, got, off, std)


# ---------------------------------------------------------------- robot file refusals and the check command


def _doc(name="nist_robocrane_6cable"):
    return tomllib.loads((ROBOT_DIR / f"{name}.toml").read_text())


def test_wrong_shape_is_refused_with_the_field():
    doc = _doc()
    doc["cables"][1]["entry_point_m"] = [1.0, 2.0]
    with pytest.raises(RobotFileError, match=r"cables\[1\] \(cable 2\)\.entry_point_m: expected a list of 3"):
        robot_from_dict(doc, "r.toml")


def test_duplicate_cable_is_refused():
    doc = _doc()
    doc["cables"][3] = dict(doc["cables"][2])
    with pytest.raises(RobotFileError, match=r"cables\[3\] \(cable 4\): duplicates cable 3"):
        robot_from_dict(doc, "r.toml")


def test_exit_point_inside_the_workspace_is_refused():
    doc = _doc("ipanema1_8cable")
    doc["cables"][4]["entry_point_m"] = [0.5, 0.5, 1.0]
    with pytest.raises(RobotFileError, match=r"cables\[4\] \(cable 5\)\.entry_point_m: .* inside the workspace box"):
        robot_from_dict(doc, "r.toml")


def test_anchor_with_pulley_fields_and_unknown_models_are_refused():
    doc = _doc()
    doc["cables"][0]["radius_m"] = 0.03
    with pytest.raises(RobotFileError, match=r"cables\[0\] \(cable 1\): an anchor cable has no pulley"):
        robot_from_dict(doc, "r.toml")
    doc = _doc()
    doc["cables"][2]["model"] = "eyelet"
    with pytest.raises(RobotFileError, match=r"cables\[2\] \(cable 3\)\.model: expected one of"):
        robot_from_dict(doc, "r.toml")
    doc = _doc()
    doc["configuration"] = "hanging"
    with pytest.raises(RobotFileError, match="configuration: expected one of"):
        robot_from_dict(doc, "r.toml")
    doc = _doc()
    doc["controlled_coordinates"] = ["x", "y", "z", "yaw"]
    with pytest.raises(RobotFileError, match="controlled_coordinates"):
        robot_from_dict(doc, "r.toml")


@pytest.mark.parametrize("path", ROBOT_FILES, ids=IDS)
def test_robot_check_command(path, capsys):
    from cablepose.cli import main

    assert main(["robot", "check", path]) == 0
    out = capsys.readouterr().out
    robot = load_robot(path)
    assert f"cables:        {robot.n_cables} " in out and "robot file OK" in out
    assert ("sl " in out) == robot.has_swivels


def test_robot_check_refuses_a_bad_file_with_exit_2(tmp_path, capsys):
    from cablepose.cli import main

    doc = (ROBOT_DIR / "nist_robocrane_6cable.toml").read_text().replace("entry_point_m = [0.0, 3.4642, 3.0]",
                                                                       "entry_point_m = [0.0, 3.4642]", 1)
    bad = tmp_path / "bad.toml"
    bad.write_text(doc)
    assert main(["robot", "check", str(bad)]) == 2
    assert "cable 5).entry_point_m" in capsys.readouterr().err


def test_robot_files_are_found():
    assert all(os.path.exists(f) for f in ROBOT_FILES)


@pytest.mark.parametrize("name", ["three_cable_swivel", "ipanema1_8cable"])
def test_dynamics_of_any_robot_rest_at_equilibrium_and_swing_when_pushed(name):
    from cablepose.sim.dynamics import simulate_swing

    robot = load_robot(ROBOT_DIR / f"{name}.toml")
    box = workspace_box(robot)
    c = box.mean(axis=0)
    c[:2] = np.asarray(robot.entry_points_m)[:, :2].mean(axis=0)
    center = (c[0], c[1], c[2], 0.0)
    still = simulate_swing(robot, 0.5, 100.0, center=center, pushes=(), hand=None)
    assert np.abs(still.truth - still.truth[0]).max() < 1e-6
    assert np.abs(equilibrium_residual(robot, still.truth[:1], still.tensions_n[:1])).max() < 1e-3 * robot.mass_kg
    pushed = simulate_swing(robot, 1.0, 100.0, center=center)
    assert np.degrees(np.ptp(pushed.truth[:, 3:5], axis=0)).max() > 1.0  # the push makes it swing
    assert (pushed.tensions_n > 0).all()  # taut throughout
