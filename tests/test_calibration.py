"""Self-calibration (issue 9): model and Jacobians, corrections, estimator, observability, files, CLI."""

from __future__ import annotations

import tomllib

import gtsam
import numpy as np
import pytest

from cablepose.calibration import (
    apply_calibration,
    calibrate,
    calibration_crb,
    default_prior,
    miscalibrated_measurements,
    parse_groups,
    read_calibration,
    startup_calibration,
    write_calibration,
)
from cablepose.calibration.files import CalibrationFileError
from cablepose.calibration.model import calibrated_model, retract_calibration, stream_rates
from cablepose.calibration.params import GROUPS, Calibration, group_slices, parameter_names
from cablepose.models.lie import so3_exp, so3_log
from cablepose.models.measurements import predict
from cablepose.models.rotations import rotation_from_rpy, wrap_angle

from conftest import drifting_swing, noisy_readings, random_workspace_poses

N_CAB = 4


def swing(N: int, rate_hz: float = 100.0, seed: int = 0):
    """A swinging platform (roll/pitch 8 deg near 1 Hz) drifting through the workspace."""
    return drifting_swing(N, rate_hz, seed, 8, 0.9, 0.8)


def true_calibration(seed: int = 1, delays=(0.010, 0.005)) -> np.ndarray:
    """Offsets of the issue's targets: lengths +-2 cm, swivels +-2 deg, AHRS +-1 deg, latencies."""
    rng = np.random.default_rng(seed)
    sl = group_slices(N_CAB)
    c = np.zeros(3 * N_CAB + 5)
    c[sl["lengths"]] = rng.uniform(-0.02, 0.02, N_CAB)
    c[sl["swivels"]] = np.deg2rad(rng.uniform(-2, 2, N_CAB))
    c[sl["imu"]] = np.deg2rad(rng.uniform(-1, 1, 3))
    c[sl["imu_delay"]], c[sl["swivel_delay"]] = delays
    return c


def noisy(robot, Z, seed):
    return noisy_readings(robot, Z, seed)


# ---------------------------------------------------------------- parameters and model


def test_layout_names_and_groups(robot):
    names = parameter_names(N_CAB)
    assert len(names) == 3 * N_CAB + 5 and len(set(names)) == len(names)
    covered = np.zeros(3 * N_CAB + 5, int)
    for sl in group_slices(N_CAB).values():
        covered[sl] += 1
    assert np.all(covered == 1)
    assert parse_groups("time") == ("imu_delay", "swivel_delay")
    assert parse_groups("offsets,imu") == ("lengths", "swivels", "imu")
    with pytest.raises(ValueError, match="unknown group 'bias'"):
        parse_groups("lengths,bias")
    from cablepose.cli import calibrate as cli_cal

    assert cli_cal._GROUPS == GROUPS  # the parser's copy (no numpy at parse time) matches
    from cablepose.calibration import SELF_CALIBRATION_GROUPS

    assert parse_groups(cli_cal._DEFAULT_GROUPS_ARG) == SELF_CALIBRATION_GROUPS


def test_so3_log_check_values():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(20, 3)) * rng.uniform(0, 3.0, (20, 1))
    w = w[np.linalg.norm(w, axis=1) < 3.1]
    got = so3_log(so3_exp(w))
    np.testing.assert_allclose(got, w, atol=1e-12)
    for wi in w[:5]:
        np.testing.assert_allclose(so3_log(so3_exp(wi[None]))[0], gtsam.Rot3.Logmap(gtsam.Rot3.Expmap(wi)), atol=1e-12)
    np.testing.assert_allclose(so3_log(np.eye(3)[None]), np.zeros((1, 3)), atol=0)


def test_retract_calibration_composes_mounting_rotation():
    c = np.zeros(3 * N_CAB + 5)
    sl = group_slices(N_CAB)["imu"]
    c[sl] = [0.01, -0.02, 0.03]
    d = np.zeros_like(c)
    d[sl] = [0.002, 0.001, -0.004]
    d[0] = 0.5
    out = retract_calibration(c, N_CAB, d)
    assert out[0] == 0.5
    R = so3_exp(c[sl][None])[0] @ so3_exp(d[sl][None])[0]
    np.testing.assert_allclose(so3_exp(out[sl][None])[0], R, atol=1e-14)


def _model_at(robot, pose: gtsam.Pose3, c, rates):
    M = pose.matrix()
    return calibrated_model(robot, M[None, :3, :3], M[None, :3, 3], c, rates, jacobians=False)[0][0]


def test_pose_jacobian_matches_numerical_through_retract(robot):
    rng = np.random.default_rng(7)
    X = random_workspace_poses(rng, 6)
    c = true_calibration(2)
    c[group_slices(N_CAB)["scale"]] = rng.uniform(-0.01, 0.01, N_CAB)
    rates = rng.normal(size=(6, robot.n_channels))
    h, valid, Jp, Jc = calibrated_model(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], c, rates)
    assert valid.all()
    ang = robot.angle_channels
    for k in range(X.shape[0]):
        T = gtsam.Pose3(gtsam.Rot3(rotation_from_rpy(X[k, 3:])), X[k, :3])
        num = np.empty((robot.n_channels, 6))
        for j in range(6):
            xi = np.zeros(6)
            xi[j] = 1e-6
            d = _model_at(robot, T.retract(xi), c, rates[k:k + 1]) - _model_at(robot, T.retract(-xi), c, rates[k:k + 1])
            d[ang] = wrap_angle(d[ang])
            num[:, j] = d / 2e-6
        np.testing.assert_allclose(Jp[k], num, rtol=1e-5, atol=1e-7)


def test_calibration_jacobian_matches_numerical_through_retract(robot):
    rng = np.random.default_rng(8)
    X = random_workspace_poses(rng, 5)
    R, p = rotation_from_rpy(X[:, 3:]), X[:, :3]
    c = true_calibration(3)
    c[group_slices(N_CAB)["scale"]] = rng.uniform(-0.01, 0.01, N_CAB)
    rates = rng.normal(size=(5, robot.n_channels))
    _, _, _, Jc = calibrated_model(robot, R, p, c, rates)
    ang = robot.angle_channels
    num = np.empty_like(Jc)
    for j in range(c.size):
        d = np.zeros_like(c)
        d[j] = 1e-7
        hp = calibrated_model(robot, R, p, retract_calibration(c, N_CAB, d), rates, jacobians=False)[0]
        hm = calibrated_model(robot, R, p, retract_calibration(c, N_CAB, -d), rates, jacobians=False)[0]
        diff = hp - hm
        diff[:, ang] = wrap_angle(diff[:, ang])
        num[:, :, j] = diff / 2e-7
    np.testing.assert_allclose(Jc, num, rtol=1e-5, atol=1e-7)
    # offsets enter with identity (measured = model + offset), delays with minus the rate
    sl = group_slices(N_CAB)
    np.testing.assert_array_equal(Jc[:, :N_CAB, sl["lengths"]], np.broadcast_to(np.eye(N_CAB), (5, N_CAB, N_CAB)))
    np.testing.assert_array_equal(Jc[:, 2 * N_CAB:, sl["imu_delay"].start], -rates[:, 2 * N_CAB:])


def test_model_without_calibration_is_the_nominal_model(robot):
    X = random_workspace_poses(np.random.default_rng(4), 10)
    R, p = rotation_from_rpy(X[:, 3:]), X[:, :3]
    h = calibrated_model(robot, R, p, np.zeros(3 * N_CAB + 5), None, jacobians=False)[0]
    np.testing.assert_allclose(h, predict(robot, R, p, jacobians=False).h, atol=1e-13)


def test_stream_rates_check_values(robot):
    t = np.arange(500) / 100.0
    f = 0.9
    h = np.zeros((t.size, robot.n_channels))
    h[:, 0] = 0.2 * np.sin(2 * np.pi * f * t)
    h[:, -1] = wrap_angle(3.0 + 2.0 * t)  # an angle that wraps through +-pi at 2 rad/s
    rate = stream_rates(t, h, robot.angle_channels, 0.08)
    inner = slice(10, -10)
    np.testing.assert_allclose(rate[inner, 0], 0.2 * 2 * np.pi * f * np.cos(2 * np.pi * f * t[inner]), atol=1e-4)
    np.testing.assert_allclose(rate[:, -1], 2.0, atol=1e-9)
    h[100, 0] = np.nan
    assert np.isnan(stream_rates(t, h, robot.angle_channels, 0.08)[[96, 104], 0]).all()


def test_apply_inverts_the_static_miscalibration_exactly(robot):
    t, X = swing(200)
    c = true_calibration(5, delays=(0.0, 0.0))
    c[group_slices(N_CAB)["scale"]] = [0.004, -0.002, 0.001, 0.0]
    Z = miscalibrated_measurements(robot, t, X, c)
    Z0 = Z.copy()
    cal = Calibration(N_CAB, c, np.ones_like(c), np.ones(c.size, bool), np.zeros_like(c), np.ones_like(c))
    fixed = apply_calibration(robot, t, Z, cal)
    np.testing.assert_array_equal(Z, Z0)  # input untouched
    nominal = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h
    err = fixed - nominal
    err[:, robot.angle_channels] = wrap_angle(err[:, robot.angle_channels])
    assert np.max(np.abs(err)) < 1e-12


def test_apply_undoes_latency_to_interpolation_accuracy(robot):
    t, X = swing(400)
    c = np.zeros(3 * N_CAB + 5)
    sl = group_slices(N_CAB)
    c[sl["imu_delay"]], c[sl["swivel_delay"]] = 0.013, 0.005
    Z = miscalibrated_measurements(robot, t, X, c)
    assert np.isnan(Z[0, 2 * N_CAB:]).all() and np.isfinite(Z[0, :N_CAB]).all()  # no AHRS reading before t0
    cal = Calibration(N_CAB, c, np.ones_like(c), np.ones(c.size, bool), np.zeros_like(c), np.ones_like(c))
    fixed = apply_calibration(robot, t, Z, cal)
    assert np.isnan(fixed[-1, 2 * N_CAB:]).all()  # the shifted time leaves the log: missing, not invented
    nominal = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h
    ok = np.isfinite(fixed).all(axis=1)
    assert ok.sum() >= 395
    err = wrap_angle(fixed[ok] - nominal[ok])[:, N_CAB:]
    raw = wrap_angle(Z[ok] - nominal[ok])[:, N_CAB:]
    assert np.max(np.abs(err)) < 2e-4 < np.nanmax(np.abs(raw))  # linear interpolation of a 1 Hz swing at 100 Hz


# ---------------------------------------------------------------- estimator


@pytest.fixture(scope="module")
def swing_case(robot):
    t, X = swing(4000)  # 40 s: enough swing for every group to be observable
    c = true_calibration(1)
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, c), 11)
    return t, X, c, Z, calibrate(robot, t, Z)


def test_calibrate_recovers_every_parameter_with_honest_std(robot, swing_case):
    t, X, c, Z, res = swing_case
    cal = res.calibration
    asked = np.isin(np.array([g for g in parameter_groups_list()]), cal.info["groups"])
    assert cal.estimated[asked].all() and not cal.estimated[~asked].any()
    z = (cal.value - c) / cal.std
    assert np.max(np.abs(z[asked])) < 3.5
    crb = calibration_crb(robot, t, X, c)
    ratio = cal.std[asked] / crb[asked]
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5))
    assert res.used.sum() >= 3990
    assert np.nanmax(np.abs(res.xyz_rpy[res.used, :3] - X[res.used, :3])) < 0.03
    assert "converged" in res.stop_reason


def fast_swing(N: int, rate_hz: float = 100.0, seed: int = 0):
    """A fast swing: roll 6 deg at 4 Hz and pitch 6 deg at 5 Hz, with 1 deg / 3-4 mm
    components at 11-12 Hz (the cable-stretch modes), drifting through the workspace."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) / rate_hz
    ph = rng.uniform(0, 2 * np.pi, 9)
    X = np.empty((N, 6))
    X[:, 0] = 0.3 * np.sin(2 * np.pi * 0.05 * t + ph[0]) + 0.003 * np.sin(2 * np.pi * 12 * t + ph[6])
    X[:, 1] = 0.3 * np.sin(2 * np.pi * 0.07 * t + ph[1])
    X[:, 2] = 0.6 + 0.2 * np.sin(2 * np.pi * 0.04 * t + ph[2]) + 0.004 * np.sin(2 * np.pi * 11 * t + ph[7])
    X[:, 3] = np.deg2rad(6) * np.sin(2 * np.pi * 4.0 * t + ph[3]) + np.deg2rad(1) * np.sin(2 * np.pi * 12 * t + ph[8])
    X[:, 4] = np.deg2rad(6) * np.sin(2 * np.pi * 5.0 * t + ph[4])
    X[:, 5] = np.deg2rad(20) * np.sin(2 * np.pi * 0.03 * t + ph[5])
    return t, X


def test_delays_exact_on_a_fast_swing_without_noise(robot):
    # noise-free readings of the exact delayed forward model: the first-order delay model with
    # the +-80 ms stencil's attenuated rates was 1.9 ms (2.2 std) off on the AHRS delay and
    # 0.8 ms on the swivels'; the shifted-stream model's fixed point is the exact one
    sl = group_slices(N_CAB)
    t, X = fast_swing(2000)
    c = np.zeros(3 * N_CAB + 5)
    c[sl["lengths"]] = 0.01
    c[sl["imu"]] = np.deg2rad([0.5, -0.3, 0.8])
    c[sl["imu_delay"]], c[sl["swivel_delay"]] = 0.010, 0.005
    res = calibrate(robot, t, miscalibrated_measurements(robot, t, X, c))
    cal = res.calibration
    d = [sl["imu_delay"].start, sl["swivel_delay"].start]
    assert cal.estimated[d].all()
    err = np.abs(cal.value[d] - c[d])
    assert np.all(err < 1e-4), err  # s
    assert np.all(err < 0.1 * cal.std[d])
    assert "converged" in res.stop_reason


def test_delays_honest_on_a_fast_swing(robot):
    # six noisy fast swings with known delays: every estimate within 3 reported std, no bias
    # (mean z was +1.5 / +1.4 with the first-order model) and a z spread near 1 (was 1.7 / 1.6;
    # the attenuated rates make the reported std slightly conservative, rms z about 0.7)
    sl = group_slices(N_CAB)
    d = [sl["imu_delay"].start, sl["swivel_delay"].start]
    zs = []
    for seed in range(6):
        t, X = fast_swing(2000, seed=seed)
        rng = np.random.default_rng(100 + seed)
        c = np.zeros(3 * N_CAB + 5)
        c[sl["lengths"]] = rng.uniform(-0.02, 0.02, N_CAB)
        c[sl["swivels"]] = np.deg2rad(rng.uniform(-2, 2, N_CAB))
        c[sl["imu"]] = np.deg2rad(rng.uniform(-1, 1, 3))
        c[sl["imu_delay"]], c[sl["swivel_delay"]] = 0.010, 0.005
        Z = miscalibrated_measurements(robot, t, X, c) + rng.normal(size=(t.size, robot.n_channels)) * robot.channel_std
        cal = calibrate(robot, t, Z).calibration
        assert cal.estimated[d].all()
        zs.append((cal.value[d] - c[d]) / cal.std[d])
    zs = np.array(zs)
    assert np.max(np.abs(zs)) < 3.0, zs
    assert np.all(np.abs(zs.mean(axis=0)) < 0.8), zs.mean(axis=0)
    rms = np.sqrt(np.mean(zs ** 2, axis=0))
    assert np.all((rms > 0.4) & (rms < 1.3)), rms


def test_delays_not_claimed_from_rate_noise_on_the_pumped_swing(robot):
    # the simulator's pumped free swing with locked winches: the lengths hardly move, so the
    # common delay of the AHRS and swivels against them is seen only through the fast
    # cable-stretch motion, which the +-80 ms stencil does not resolve; the Cramer-Rao bound at
    # the true poses is ~10 ms on 12 s. The first-order model's information at the estimated
    # poses (rate noise: its std halves with the stencil's width) gave 0.0 +- 4.2 ms
    # "estimated" with relaxed limits. A delay must be unobservable or carry a std of at least
    # 2/3 of the bound.
    from cablepose.calibration.params import OBSERVABILITY_LIMIT
    from cablepose.sim.dynamics import simulate_regime

    sim = simulate_regime(robot, "swing", 12.0, 100.0)
    t, X = sim.t, sim.truth
    sl = group_slices(N_CAB)
    c = np.zeros(3 * N_CAB + 5)
    c[sl["imu_delay"]], c[sl["swivel_delay"]] = 0.010, 0.005
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, c), 5)
    relaxed = {**OBSERVABILITY_LIMIT, "imu_delay": 1.0, "swivel_delay": 1.0, "ratio": 10.0}
    cal = calibrate(robot, t, Z, limits=relaxed).calibration
    crb = calibration_crb(robot, t, X, c)
    for g in ("imu_delay", "swivel_delay"):
        j = sl[g].start
        assert not cal.estimated[j] or cal.std[j] >= crb[j] * 2 / 3, (g, cal.std[j], crb[j])
    from cablepose.calibration.solver import STENCIL_RATIO_LIMIT

    assert all(cal.info["rate_stencil_ratio"][g] < STENCIL_RATIO_LIMIT for g in ("imu_delay", "swivel_delay"))
    # not resolved by the stencil: marginalized in the solve (not held at the prior), reported unobservable
    assert {"imu_delay_s", "swivel_delay_s"} <= set(cal.info["stencil_unresolved"]) <= set(cal.unobservable)
    assert not {"imu_delay_s", "swivel_delay_s"} & set(cal.info["held_at_prior"])
    # the AHRS mounting (roll and pitch axes) is still estimated, honestly, with the delays marginalized
    z = (cal.value - c) / cal.std
    imu = np.arange(sl["imu"].start, sl["imu"].stop)
    assert cal.estimated[imu[:2]].all() and np.max(np.abs(z[imu[cal.estimated[imu]]])) < 3.5


def test_shift_delayed_streams_is_the_latency_correction(robot):
    # the solver's shifted log and apply_calibration's correction use the same interpolation
    from cablepose.calibration.model import shift_delayed_streams

    t, X = swing(300)
    c = true_calibration(3, delays=(0.013, -0.004))
    Z = noisy(robot, miscalibrated_measurements(robot, t, X, c), 4)
    Zs, shift = shift_delayed_streams(robot, t, Z, c)
    sl = group_slices(N_CAB)
    expect = np.zeros_like(c)
    expect[sl["imu_delay"]], expect[sl["swivel_delay"]] = 0.013, -0.004
    np.testing.assert_array_equal(shift, expect)
    np.testing.assert_array_equal(Zs[:, :N_CAB], Z[:, :N_CAB])  # lengths: the time reference
    static = c.copy()
    static[sl["imu_delay"]] = static[sl["swivel_delay"]] = 0.0
    cal = Calibration(N_CAB, c, np.ones_like(c), np.ones(c.size, bool), np.zeros_like(c), np.ones_like(c))
    cal0 = Calibration(N_CAB, static, np.ones_like(c), np.ones(c.size, bool), np.zeros_like(c), np.ones_like(c))
    np.testing.assert_array_equal(apply_calibration(robot, t, Z, cal), apply_calibration(robot, t, Zs, cal0))
    # a reading 13 ms later lies between samples k+1 and k+2 (100 Hz)
    k = 100
    w = 0.3
    a, b = Z[k + 1, 2 * N_CAB:], Z[k + 2, 2 * N_CAB:]
    np.testing.assert_allclose(Zs[k, 2 * N_CAB:], a + w * wrap_angle(b - a), atol=1e-12)
    assert np.isnan(Zs[-1, 2 * N_CAB:]).all() and np.isnan(Zs[0, N_CAB:2 * N_CAB]).all()


def parameter_groups_list():
    from cablepose.calibration.params import parameter_groups

    return parameter_groups(N_CAB)


def test_calibration_makes_dk_accurate(robot, swing_case):
    from cablepose.solvers.batch import solve_batch
    from cablepose.solvers.termination import set_b

    t, X, c, Z, res = swing_case
    err = {}
    for name, Zc in (("raw", Z), ("calibrated", apply_calibration(robot, t, Z, res.calibration))):
        traj = solve_batch(robot, Zc, set_b(robot, 3.0), covariance=False)
        ok = traj.ok
        err[name] = np.nanmean(np.linalg.norm(traj.xyz_rpy[ok, :3] - X[ok, :3], axis=1))
    assert err["calibrated"] < 0.25 * err["raw"]


def test_outliers_do_not_move_the_calibration(robot, swing_case):
    t, X = swing(1500)
    c = true_calibration(1, delays=(0.0, 0.0))
    c[group_slices(N_CAB)["imu"]] = 0.0  # only the offsets are unknown (and estimated)
    Zs = noisy(robot, miscalibrated_measurements(robot, t, X, c), 21)
    rows = np.random.default_rng(2).choice(1500, 15, replace=False)
    Zs[rows, 1] += 0.10  # 10 cm spikes on l2 in 1 % of the rows
    Zs[rows[:5], N_CAB + 2] += np.deg2rad(30)  # and 30 deg on sigma3
    zmax = {}
    for loss in ("huber", "none"):
        cal = calibrate(robot, t, Zs, groups="offsets", loss=loss).calibration
        assert cal.estimated[: 2 * N_CAB].all()
        zmax[loss] = np.max(np.abs((cal.value - c) / cal.std)[cal.estimated])
    assert zmax["huber"] < 3.5 < zmax["none"]


@pytest.fixture(scope="module")
def quasi_static(robot):
    from cablepose.sim.statics import solve_statics
    from cablepose.sim.trajectories import paper_trajectory

    tr = paper_trajectory(rate_hz=100.0)
    sel = slice(0, 2000)
    st = solve_statics(robot, tr.controlled[sel])
    c = true_calibration(4)
    Z = noisy(robot, miscalibrated_measurements(robot, tr.t[sel], st.xyz_rpy, c), 12)
    return tr.t[sel], st.xyz_rpy, c, Z


@pytest.mark.parametrize("sensors", ["sli", "li"])
def test_quasi_static_time_offsets_unobservable_and_kept_at_prior(robot, quasi_static, sensors):
    t, X, c, Z = quasi_static
    prior = default_prior(robot)
    sl = group_slices(N_CAB)
    pv = prior.prior_value.copy()
    pv[sl["imu_delay"]] = 0.002  # a non-zero prior value: unobservable parameters must return it exactly
    prior = Calibration(N_CAB, pv, prior.prior_std, prior.estimated, pv.copy(), prior.prior_std.copy())
    cal = calibrate(robot, t, Z, sensors=sensors, prior=prior).calibration
    delays = ["imu_delay_s"] + (["swivel_delay_s"] if "s" in sensors else [])
    assert set(delays) <= set(cal.unobservable)
    for j in np.flatnonzero(~cal.estimated):
        assert cal.value[j] == pv[j] and cal.std[j] == prior.prior_std[j]
    if sensors == "li":
        assert {f"l{i}_offset_m" for i in range(1, 5)} <= set(cal.unobservable)
    # nothing that is reported estimated is off by more than 3.5 of its std
    z = (cal.value - c) / cal.std
    assert np.all(np.abs(z[cal.estimated]) < 3.5)


def test_startup_calibration_relative_encoders(robot):
    poses = np.array([[0.0, 0.0, 0.6, 0, 0, 0], [0.4, 0.3, 0.5, 0.02, -0.03, 0.3],
                      [-0.4, 0.2, 0.8, -0.03, 0.02, -0.4], [0.2, -0.4, 0.4, 0.0, 0.04, 0.1],
                      [-0.3, -0.3, 0.9, 0.03, 0.0, 0.5]])
    X = np.repeat(poses, 60, axis=0)
    t = np.arange(X.shape[0]) / 100.0
    clean = miscalibrated_measurements(robot, t, X, np.zeros(3 * N_CAB + 5))
    start = clean[0].copy()
    Z = noisy(robot, clean, 3)
    Z[:, :2 * N_CAB] -= start[:2 * N_CAB]  # increments from the power-on pose
    guess = poses[0] + np.array([0.05, -0.04, 0.03, 0.0, 0.0, 0.05])
    res = startup_calibration(robot, t, Z, guess)
    cal = res.calibration
    sl = group_slices(N_CAB)
    truth = np.zeros(3 * N_CAB + 5)
    truth[sl["lengths"]] = -start[:N_CAB]
    truth[sl["swivels"]] = -start[N_CAB:2 * N_CAB]
    est = cal.estimated
    assert est[sl["lengths"]].all() and est[sl["swivels"]].all()
    assert np.max(np.abs(wrap_angle(cal.value - truth)[est] / cal.std[est])) < 3.5
    assert np.mean(np.linalg.norm(res.xyz_rpy[:, :3] - X[:, :3], axis=1)) < 0.006
    with pytest.raises(ValueError, match="start_xyz_rpy"):
        startup_calibration(robot, t, Z, [0.0, 0.0])


def test_cli_startup_calibration(robot, tmp_path):
    from cablepose.cli import main
    from cablepose.io.logs import log_frame, write_log

    poses = np.array([[0.0, 0.0, 0.6, 0, 0, 0], [0.4, 0.3, 0.5, 0.02, -0.03, 0.3], [-0.4, 0.2, 0.8, -0.03, 0.02, -0.4],
                      [0.2, -0.4, 0.4, 0.0, 0.04, 0.1]])
    X = np.repeat(poses, 50, axis=0)
    t = np.arange(X.shape[0]) / 100.0
    clean = miscalibrated_measurements(robot, t, X, np.zeros(3 * N_CAB + 5))
    Z = noisy(robot, clean, 4)
    Z[:, :2 * N_CAB] -= clean[0, :2 * N_CAB]  # relative encoders: negative lengths in the log
    log = tmp_path / "startup.parquet"
    write_log(log, log_frame(robot, t, Z, None, X), {})
    cal = tmp_path / "cal.toml"
    assert main(["calibrate", str(log), "--startup", "--start-xyz-m", "0.04", "-0.03", "0.62", "--groups", "offsets",
                 "--out", str(cal)]) == 0
    doc = tomllib.loads(cal.read_text())
    got = np.array(doc["length_offset"]["value"])
    std = np.array(doc["length_offset"]["std"])
    assert all(doc["length_offset"]["estimated"])
    assert np.max(np.abs(got + clean[0, :N_CAB]) / std) < 3.5
    assert main(["calibrate", str(log), "--startup", "--out", str(cal)]) == 2  # no start pose given


def test_bad_input_is_refused(robot):
    t, X = swing(50)
    Z = miscalibrated_measurements(robot, t, X, np.zeros(3 * N_CAB + 5))
    with pytest.raises(ValueError, match="measurements: expected shape"):
        calibrate(robot, t, Z[:, :5])
    with pytest.raises(ValueError, match="strictly increasing"):
        calibrate(robot, t[::-1].copy(), Z)
    with pytest.raises(ValueError, match="loss"):
        calibrate(robot, t, Z, loss="l1")
    with pytest.raises(ValueError, match="nothing to calibrate"):
        calibrate(robot, t, np.full_like(Z, np.nan))


# ---------------------------------------------------------------- files and CLI


def test_file_roundtrip_and_errors(robot, swing_case, tmp_path):
    cal = swing_case[4].calibration
    path = write_calibration(tmp_path / "cal.toml", cal, robot, {"log_file": "x.parquet", "log_sha256": "ab"})
    back = read_calibration(path, robot)
    for f in ("value", "std", "prior_value", "prior_std"):
        np.testing.assert_allclose(getattr(back, f), getattr(cal, f), rtol=1e-14, atol=1e-300)
    np.testing.assert_array_equal(back.estimated, cal.estimated)
    doc = tomllib.loads(path.read_text())
    assert doc["calibration"]["log_sha256"] == "ab" and doc["calibration"]["sensors"] == "sli"
    assert doc["swivel_offset"]["unit"] == "deg"
    text = path.read_text().replace('[imu_delay]\nunit = "s"\nvalue = [', '[imu_delay]\nunit = "s"\nvalue = [1.0, ')
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(CalibrationFileError, match=r"\[imu_delay\]\.value: expected 1 finite"):
        read_calibration(tmp_path / "bad.toml", robot)
    (tmp_path / "other.toml").write_text("[calibration]\nformat = 'x'\n")
    with pytest.raises(CalibrationFileError, match="not a cablepose calibration file"):
        read_calibration(tmp_path / "other.toml", robot)
    with pytest.raises(ValueError, match="must end in .toml"):
        write_calibration(tmp_path / "cal.txt", cal, robot)


def test_cli_calibrate_then_estimate(robot, swing_case, tmp_path, capsys):
    from cablepose.cli import main
    from cablepose.io.logs import log_frame, read_table, write_log

    t, X, c, Z, _ = swing_case
    sel = slice(0, 800)
    log = tmp_path / "swing.parquet"
    write_log(log, log_frame(robot, t[sel], Z[sel], None, X[sel]), {})
    cal = tmp_path / "cal.toml"
    assert main(["calibrate", str(log), "--out", str(cal)]) == 0
    doc = tomllib.loads(cal.read_text())
    assert doc["calibration"]["samples_total"] == 800 and len(doc["calibration"]["log_sha256"]) == 64
    errs = {}
    for name, extra in (("raw", []), ("file", ["--calibration", str(cal)]), ("self", ["--self-calibrate"])):
        out = tmp_path / f"{name}.parquet"
        # uncalibrated, the 2 cm / 2 deg offsets make the gate reject channels on most rows: a
        # finding (exit 5, the results written); calibrated, a clean run
        rc = main(["estimate", str(log), "--mode", "batch", "--quiet", "--out", str(out)] + extra)
        assert rc == (0 if extra else rc) and rc in (0, 5)
        est = read_table(out)
        # every row with a pose: uncalibrated, the gate may refuse (not solve) rows whose offsets
        # no single channel's removal explains, and those rows keep their pose
        ok = np.isfinite(est["x"].to_numpy())
        errs[name] = np.mean(np.linalg.norm(est[["x", "y", "z"]].to_numpy()[ok] - X[sel][ok, :3], axis=1))
        if extra:
            assert est["solved"].mean() > 0.99
    assert errs["file"] < 0.3 * errs["raw"]
    assert errs["self"] == pytest.approx(errs["file"], rel=1e-6)
    capsys.readouterr()
    assert main(["calibrate", str(log), "--out", str(tmp_path / "cal.json")]) == 2
    assert "must end in .toml" in capsys.readouterr().err
    assert main(["estimate", str(log), "--out", str(tmp_path / "e.parquet"), "--calibration",
                 str(tmp_path / "missing.toml")]) == 2


# ---------------------------------------------------------------- a poorly determined parameter is marginalized


@pytest.fixture(scope="module")
def raster_case(robot):
    """The whole eq. 18 raster (1500 samples over 3650 s): offsets well determined, the AHRS
    mounting (1 deg per axis) correlated with them and above its 0.25 deg limit."""
    from cablepose.sim.statics import solve_statics
    from cablepose.sim.trajectories import paper_trajectory

    tr = paper_trajectory(samples=1500)
    X = solve_statics(robot, tr.controlled).xyz_rpy
    c = true_calibration(6)
    c[group_slices(N_CAB)["imu"]] = np.deg2rad([0.9, -1.0, 1.0])
    clean = miscalibrated_measurements(robot, tr.t, X, c)
    return tr.t, X, c, clean, calibration_crb(robot, tr.t, X, c)


def test_poorly_determined_mounting_is_marginalized_not_held(robot, raster_case):
    """Issue 9: holding the unobservable mounting at its zero prior while solving the offsets
    biased them by their correlation with it, and the honest std that carried the bias was
    1.75-1.9x the Cramer-Rao bound. Marginalized, the offsets' std is the bound and, on
    noise-free readings, their error is a small fraction of it."""
    t, X, c, clean, crb = raster_case
    sl = group_slices(N_CAB)
    res = calibrate(robot, t, clean)
    cal = res.calibration
    off = np.r_[sl["lengths"], sl["swivels"]]
    assert cal.estimated[off].all()
    assert np.max(np.abs(cal.value[off] - c[off]) / crb[off]) < 0.25  # holding the mounting at zero: 2.1
    # the rule is kept: the mounting is reported unobservable, returned at the prior exactly
    assert set(cal.unobservable) >= {"imu_rotvec_x_rad", "imu_rotvec_y_rad", "imu_rotvec_z_rad"}
    m = sl["imu"]
    np.testing.assert_array_equal(cal.value[m], cal.prior_value[m])
    np.testing.assert_array_equal(cal.std[m], cal.prior_std[m])
    cov_m = res.covariance[m]
    np.testing.assert_allclose(cov_m[:, m], np.diag(cal.prior_std[m] ** 2))
    assert not np.any(cov_m[:, off])
    # every requested parameter's marginal std (estimated or not) is the bound's
    names = cal.names
    for j in np.flatnonzero(np.isin(parameter_groups_list(), cal.info["groups"])):
        ratio = cal.info["marginal_std"][names[j]] / crb[j]
        assert 0.9 < ratio < 1.1, (names[j], ratio)
        assert cal.info["limit"][names[j]] > 0


def test_noisy_offsets_std_at_the_bound_with_a_large_mounting(robot, raster_case):
    t, X, c, clean, crb = raster_case
    Z = noisy(robot, clean, 31)
    cal = calibrate(robot, t, Z).calibration
    off = np.r_[group_slices(N_CAB)["lengths"], group_slices(N_CAB)["swivels"]]
    assert cal.estimated[off].all()
    ratio = cal.std[off] / crb[off]
    assert np.all((ratio > 0.9) & (ratio < 1.15)), ratio  # holding the mounting at zero: 1.1-1.9
    assert np.max(np.abs((cal.value[off] - c[off]) / cal.std[off])) < 3.5
