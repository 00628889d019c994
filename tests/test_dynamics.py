"""Dynamic simulator (issue 8 item 1): the model against the statics, energy conservation, rest
at the statics equilibrium, small-swing frequencies against the linearized model, driven
winches, regimes."""

import numpy as np
import pytest

from cablepose.io.logs import read_log
from cablepose.models.kinematics import cable_kinematics
from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy
from cablepose.sim import dynamics as D
from cablepose.sim.simulate import Simulation, save_simulation
from cablepose.sim.statics import equilibrium_residual, solve_statics
from cablepose.sim.trajectories import Trajectory, trapezoidal_profile

CENTER = (0.0, 0.0, 0.5, 0.0)
OFF_CENTER = (0.3, 0.1, 0.5, 0.0)  # SPEC section 6 check pose: roll 1.575 deg, pitch -6.153 deg


@pytest.fixture(scope="module")
def undamped(robot):
    prm = D.cable_parameters(robot, damping=False)
    X_eq, rest, tau = D._locked_at(robot, CENTER, prm)
    freqs, shapes = D.swing_modes(robot, X_eq, rest, prm)
    return prm, X_eq, rest, freqs, shapes


def _pushed(robot, X_eq, freqs, shapes, amplitudes_deg):
    y0 = D.initial_state(robot, X_eq)
    y0[7:13] += D._modal_velocity(freqs, shapes, np.deg2rad(amplitudes_deg))
    return y0


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for rpy in rng.uniform(-3, 3, (20, 3)) * [1, 0.5, 1]:
        R = rotation_from_rpy(rpy)
        q = D.quat_from_rotation(R)
        assert abs(np.linalg.norm(q) - 1) < 1e-15 and q[0] >= 0
        np.testing.assert_allclose(D.rotation_from_quat(q), R, atol=1e-14)
        np.testing.assert_allclose(D.rotation_from_quat(-3.0 * q), R, atol=1e-14)  # normalized in use


def test_rest_lengths_reproduce_the_tensions(robot):
    ea = np.array([7e4, 1e5, 1.3e5, 1e5])
    l, tau = np.array([1.8, 1.7, 1.9, 2.0]), np.array([55.0, 10.0, 120.0, 0.0])
    l0 = D.rest_lengths_for(l, tau, ea)
    np.testing.assert_allclose(ea * (l - l0) / l0, tau, rtol=1e-12, atol=1e-9)
    assert l0[-1] == l[-1]


def test_single_state_path_equals_the_vectorized_model(robot, undamped):
    prm = D.cable_parameters(robot)  # with damping
    _, X_eq, _, freqs, shapes = undamped
    t = np.linspace(0.0, 2.0, 21)
    rest = D.RestLengths.driven(t, D._locked_at(robot, CENTER, prm)[1].constant_m * (1 + 0.01 * np.sin(t))[:, None])
    model = D._Model(robot, prm, rest)
    rng = np.random.default_rng(1)
    Y = []
    for _ in range(5):
        y = _pushed(robot, X_eq, freqs, shapes, rng.uniform(-10, 10, 3))
        y[0:3] += rng.normal(0, 0.002, 3)
        Y.append(y)
    Y = np.array(Y)
    for tk in (0.3, 1.1):
        vec = D.state_derivative(model, tk, Y.T)
        assert np.abs(rest(tk)[1]).max() > 1e-4  # the rest-length rate enters the damping
        for a, b in zip(rest(tk), rest(np.array([tk, 5.0]))):  # scalar path = scipy's spline
            np.testing.assert_allclose(a, b[0], rtol=1e-14, atol=1e-15)
        for k in range(Y.shape[0]):
            single = D.state_derivative(model, tk, Y[k])
            np.testing.assert_allclose(single, vec[:, k], rtol=1e-12, atol=1e-12 * np.abs(vec[:, k]).max())
    assert np.all(rest(5.0)[1] == 0.0) and np.all(rest(np.array([5.0]))[1] == 0.0)  # held after the path
    np.testing.assert_allclose(rest(5.0)[0], rest(2.0)[0], rtol=1e-15)


@pytest.mark.parametrize("controlled", [CENTER, OFF_CENTER])
def test_statics_equilibrium_is_a_rest_state(robot, controlled):
    """At the statics pose with its rest lengths the platform does not accelerate, the cable
    tensions equal the statics tensions and the force direction is t_i of SPEC section 6."""
    prm = D.cable_parameters(robot)
    X, rest, tau_st = D._locked_at(robot, controlled, prm)
    model = D._Model(robot, prm, rest)
    y = D.initial_state(robot, X)
    vdot, wdot, tau = D._accelerations(model, 0.0, y[None])
    assert np.abs(vdot).max() < 1e-9 and np.abs(wdot).max() < 1e-9
    np.testing.assert_allclose(tau[0], tau_st, rtol=1e-9)
    if controlled == OFF_CENTER:
        np.testing.assert_allclose(np.rad2deg(X[3:5]), [1.575, -6.153], atol=1e-3)
        np.testing.assert_allclose(tau[0], [53.51, 74.49, 38.84, 50.66], atol=0.01)


def test_slack_cable_pulls_nothing(robot):
    prm = D.cable_parameters(robot)
    X, rest, _ = D._locked_at(robot, CENTER, prm)
    l0 = rest.constant_m.copy()
    l0[1] += 0.01  # cable 2 paid out by 1 cm: slack at the start pose
    model = D._Model(robot, prm, D.RestLengths.locked(l0))
    y = D.initial_state(robot, X)
    _, _, tau = D._accelerations(model, 0.0, y[None])
    R = rotation_from_rpy(X[3:])
    length = cable_kinematics(robot, R, X[:3], jacobians=False).length_m[0]
    assert tau[0, 1] == 0.0
    keep = [0, 2, 3]
    np.testing.assert_allclose(tau[0, keep], prm.axial_stiffness_n[keep] / l0[keep] * (length[keep] - l0[keep]),
                               rtol=1e-12)


def _energy_drift(robot, undamped, amplitudes_deg, duration_s):
    prm, X_eq, rest, freqs, shapes = undamped
    y0 = _pushed(robot, X_eq, freqs, shapes, amplitudes_deg)
    t = np.arange(0.0, duration_s + 1e-9, 0.01)
    res = D.integrate(robot, y0, t, rest, prm, method="LSODA", rtol=1e-9, atol=1e-10)
    model = res._model
    E = D.energy(model, t, res.states)
    E_eq = D.energy(model, [0.0], D.initial_state(robot, X_eq)[None])[0]
    return res, E, E[0] - E_eq


def test_energy_is_conserved_without_damping(robot, undamped):
    """20 s of a +-7 deg two-axis swing (taut cables): total energy constant to 1e-6
    relative, both of the total (gravity from z = 0) and of the swing's own energy (above the
    equilibrium, the stricter measure)."""
    res, E, swing = _energy_drift(robot, undamped, (7.0, 7.0, 3.0), 20.0)
    assert swing > 0.3  # joules: a real swing
    assert np.rad2deg(np.abs(res.xyz_rpy[:, 3:5]).max(axis=0)).min() > 6.0
    assert np.abs(E - E[0]).max() <= 1e-6 * abs(E[0])
    assert np.abs(E - E[0]).max() <= 1e-6 * swing


def test_energy_is_conserved_through_slack_cables(robot, undamped):
    """A larger swing slackens cables (the elastic potential 1/2 k max(0, l - l0)^2 is C1, so
    the model still conserves energy); 2 s, as the kinks make the integration costlier."""
    res, E, swing = _energy_drift(robot, undamped, (12.0, 12.0, 3.0), 2.0)
    assert res.slack.any(axis=1).sum() > 10
    assert np.abs(E - E[0]).max() <= 1e-6 * swing


def test_damped_run_comes_to_rest_at_the_statics_equilibrium(robot):
    """Pushed away from the statics pose at the SPEC check point, a strongly damped platform
    settles there (0.1 mm, 0.01 deg). The rest lengths are l0 = l EA / (EA + tau) of the
    rigid-cable statics, which makes the same pose (at rest) the elastic equilibrium; the final
    state is also checked against the statics equations themselves."""
    prm = D.cable_parameters(robot, axial_damping_n_s=400.0, linear_damping_n_s_per_m=40.0,
                             angular_damping_n_m_s=0.8)
    X, rest, tau_st = D._locked_at(robot, OFF_CENTER, prm)
    freqs, shapes = D.swing_modes(robot, X, rest, prm)
    y0 = _pushed(robot, X, freqs, shapes, (8.0, 8.0, 3.0))
    y0[0:3] += [0.01, -0.01, 0.005]
    t = np.linspace(0.0, 6.0, 601)
    res = D.integrate(robot, y0, t, rest, prm, method="LSODA", rtol=1e-8)
    E = D.energy(res._model, t, res.states)
    assert np.all(np.diff(E) <= 1e-9 * abs(E[0]))  # damping only removes energy
    assert np.rad2deg(np.abs(res.xyz_rpy[:100, 3:] - X[3:]).max()) > 3.0  # it did swing
    final = res.xyz_rpy[-1]
    assert np.linalg.norm(final[:3] - X[:3]) < 1e-4
    ang = rotation_angle_between(rotation_from_rpy(final[3:])[None], rotation_from_rpy(X[3:])[None])[0]
    assert np.rad2deg(ang) < 0.01
    assert np.abs(equilibrium_residual(robot, final, res.tensions_n[-1])).max() < 1e-3  # N, N m
    st = solve_statics(robot, [[final[0], final[1], final[2], final[5]]])
    assert np.rad2deg(np.abs(st.xyz_rpy[0, 3:5] - final[3:5]).max()) < 0.01


def test_small_swing_frequencies_match_the_linearized_model(robot, undamped):
    """Each swing mode, started alone at 0.2 deg, oscillates at |Im lambda| / 2 pi of the
    numerically linearized dynamics (within 1%); also the lowest cable-stretch mode."""
    prm, X_eq, rest, freqs, shapes = undamped
    assert np.all((freqs[:3] > 1.5) & (freqs[:3] < 2.3))  # SPEC section 10: swings at 1.5-2 Hz
    # amplitudes: 0.2 deg of swing; 10 um of stretch (the static stretch is about 1 mm: more
    # would slacken the cables, a nonlinear regime)
    for k, amplitude, periods in ((0, np.deg2rad(0.2), 3), (1, np.deg2rad(0.2), 3), (2, np.deg2rad(0.2), 3),
                                  (3, 1e-5, 6)):
        f, phi = freqs[k], shapes[k]
        y0 = D.initial_state(robot, X_eq)
        y0[7:13] += amplitude * 2 * np.pi * f * phi[:6]
        j = int(np.argmax(np.abs(phi[:6])))
        t = np.linspace(0.0, periods / f, periods * 400 + 1)
        res = D.integrate(robot, y0, t, rest, prm, method="LSODA", rtol=1e-9)
        sig = res.states[:, 7 + j]  # the mode's dominant velocity component (v_G or omega)
        s = np.sign(sig)
        idx = np.flatnonzero(s[:-1] * s[1:] < 0)
        tc = t[idx] - sig[idx] * (t[idx + 1] - t[idx]) / (sig[idx + 1] - sig[idx])
        measured = (tc.size - 1) / (2 * (tc[-1] - tc[0]))
        assert tc.size >= 2 * periods - 1
        assert measured == pytest.approx(f, rel=0.01), (k, measured, f)


def test_driven_winches_track_the_path_and_leave_a_residual_swing(robot):
    t_plan, C = trapezoidal_profile([[0.0, 0.0, 0.5], [0.3, 0.0, 0.5]], 0.3, 1.0, 100.0, dwell_s=1.0)
    tr = Trajectory(t_plan, C, {"kind": "test"})
    sim = D.simulate_driven(robot, tr, 100.0)
    st = solve_statics(robot, C)
    X, t = sim.truth, sim.t
    at_rest = t < 1.0
    assert np.abs(X[at_rest] - st.xyz_rpy[0]).max() < 1e-6  # starts at rest at the statics pose
    moving = (t > 1.0) & (t < 2.3)
    cmd = np.stack([np.interp(t[moving], t_plan, C[:, k]) for k in range(3)], axis=1)
    assert np.linalg.norm(X[moving, :3] - cmd, axis=1).max() < 0.05  # follows the winches
    after = t > 2.4  # stopped: the platform keeps swinging about the new equilibrium
    swing = np.rad2deg(X[after, 4] - st.xyz_rpy[-1, 4])
    assert np.abs(swing).max() > 0.1
    assert (np.diff(np.sign(swing)) != 0).sum() >= 2
    assert sim.metadata["dynamics"]["mode"] == "driven" and sim.metadata["simulator"] == "dynamic"


def test_swing_regime_is_a_simulation_that_saves(robot, tmp_path):
    sim = D.simulate_regime(robot, "swing", 1.0, 100.0, None, seed=3)
    assert isinstance(sim, Simulation) and len(sim) == 101
    assert sim.twist_body.shape == (101, 6)
    np.testing.assert_array_equal(sim.measurements, sim.clean)
    md = sim.metadata
    assert md["regime"] == "swing" and md["trajectory"]["kind"] == "swing"
    assert md["dynamics"]["parameters"]["axial_stiffness_n"] == [1e5] * 4
    path = save_simulation(robot, sim, tmp_path / "swing.parquet")
    log = read_log(path, robot)
    np.testing.assert_allclose(log.ground_truth, sim.truth)
    assert log.metadata["dynamics"]["method"] == "LSODA"
    with pytest.raises(ValueError, match="unknown regime"):
        D.simulate_regime(robot, "jump", 1.0)


def test_quasi_static_regime(robot):
    sim = D.simulate_regime(robot, "quasi_static", 2.0, 100.0)
    assert len(sim) == 201 and sim.metadata["regime"] == "quasi_static"
    assert sim.metadata["trajectory"]["kind"] == "paper_eq18"


def test_pushes_repeat_every_cycle_and_jump_the_velocity(robot):
    sim = D.simulate_swing(robot, 1.0, 200.0, pushes=((0.2, (5.0, 5.0, 1.0)),), cycle_s=0.5, hand=None)
    kicks = sim.metadata["dynamics"]["impulses"]
    assert [k[0] for k in kicks] == [0.2, 0.7]
    w = np.linalg.norm(sim.twist_body[:, :3], axis=1)
    assert w[:40].max() < 1e-9  # at rest until the first push
    assert w[41] > np.deg2rad(20.0)  # 5 deg at about 2 Hz: about 60 deg/s
    with pytest.raises(ValueError, match="three amplitudes"):
        D.simulate_swing(robot, 1.0, 100.0, pushes=((0.2, (5.0, 5.0)),))
    assert sim.metadata["dynamics"]["hand"] is None


def _hand(robot, undamped, schedule, **kw):
    prm, X_eq, rest, freqs, shapes = undamped
    return D.swing_hand(robot, X_eq, freqs, shapes, schedule=schedule, cycle_s=None, **kw)


def test_hand_pushes_nothing_at_rest_and_only_along_the_motion(robot, undamped):
    """The hand's force is horizontal, zero on a platform at rest (the equilibrium stays exact),
    and its power F . v_hand is >= 0 while the swing is below the target (it pumps) and <= 0
    above it (it calms); the vectorized model equals the single-state path with a hand."""
    prm, X_eq, rest, freqs, shapes = undamped
    hand = _hand(robot, undamped, ((0.0, 20.0, 20.0), (10.0, 20.0, 20.0)), yaw_hold_n_m=0.0)
    model = D._Model(robot, prm, rest, hand=hand)
    y_rest = D.initial_state(robot, X_eq)
    vdot, wdot, _ = D._accelerations(model, 1.0, y_rest[None])
    assert np.abs(vdot).max() < 1e-9 and np.abs(wdot).max() < 1e-9
    rng = np.random.default_rng(4)
    for big, sign in ((5.0, 1.0), (35.0, -1.0)):  # below / above the 20 deg target
        Y = np.array([_pushed(robot, X_eq, freqs, shapes, rng.uniform(0.5, 1.0, 3) * [big, big, 1.0]
                              * rng.choice([-1, 1], 3)) for _ in range(6)])
        R = D.rotation_from_quat(Y[:, 3:7])
        F, M = hand.wrench(1.0, R, Y, model.r_G)
        assert np.all(F[:, 2] == 0.0) and np.abs(F).max() > 0.5
        lever = np.einsum("kij,j->ki", R, -model.r_G)  # the hand at the platform origin
        v_h = Y[:, 7:10] + np.cross(np.einsum("kij,kj->ki", R, Y[:, 10:13]), lever)
        assert np.all(sign * (F * v_h).sum(1) > 0)
        np.testing.assert_allclose(M, np.cross(lever, F), atol=1e-12)
        vec = D.state_derivative(model, 1.0, Y.T)
        for k in range(Y.shape[0]):
            np.testing.assert_allclose(D.state_derivative(model, 1.0, Y[k]), vec[:, k], rtol=1e-12,
                                       atol=1e-12 * np.abs(vec[:, k]).max())
    with pytest.raises(ValueError, match="schedule"):
        D.PumpingHand(np.array([[1.0, 2.0, 3.0], [0.5, 2.0, 3.0]]), None, (0.0, 0.0), (10.0, 12.0))


def test_hand_work_is_the_energy_it_adds(robot, undamped):
    """Undamped platform pumped by the hand (yaw hold on): the total energy changes by exactly
    the work of the hand's wrench, the integral of F . v_G + M_G . omega dt (within 0.1% of the
    energy added); its moment is that of the force at the platform origin plus the yaw couple."""
    prm, X_eq, rest, freqs, shapes = undamped
    hand = _hand(robot, undamped, ((0.0, 15.0, 10.0), (3.0, 15.0, 10.0)), yaw_hold_n_m=1.0)
    y0 = _pushed(robot, X_eq, freqs, shapes, (3.0, 3.0, 1.0))
    t = np.linspace(0.0, 3.0, 6001)
    res = D.integrate(robot, y0, t, rest, prm, rtol=1e-10, atol=1e-11, hand=hand)
    model = res._model
    E = D.energy(model, t, res.states)
    Y = res.states
    R = D.rotation_from_quat(Y[:, 3:7])
    F, M = hand.wrench(t, R, Y, model.r_G)
    lever = np.einsum("kij,j->ki", R, -model.r_G)
    couple = M - np.cross(lever, F)
    assert np.abs(couple[:, :2]).max() < 1e-12 and np.abs(couple[:, 2]).max() > 1e-3
    w_world = np.einsum("kij,kj->ki", R, Y[:, 10:13])
    power = (F * Y[:, 7:10]).sum(1) + (M * w_world).sum(1)
    work = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1]) * np.diff(t))])
    added = E[-1] - E[0]
    assert added > 1.0  # joules: the hand pumped
    assert np.abs((E - E[0]) - work).max() < 1e-3 * added
    summary = res.settings["hand"]
    assert summary["work_in_j"] - summary["work_out_j"] == pytest.approx(work[-1], rel=1e-9)


def test_pumped_planar_swing_follows_its_target_and_stays_taut(robot):
    """A roll swing pumped from a 1 deg nudge along a target that ramps to 25 deg in 6 s: small
    pushes (<= 6 N per axis, against 127 N of weight; a full push adds about 11 deg a cycle here)
    make the amplitude follow the target (+-2.5 deg), the cables stay taut (all tensions > 10 N,
    no snap above the 200 N bound), the pitch stays small, and the motion summary sees the
    amplitude-dependent frequency and the bounce at twice it."""
    sched = ((0.0, 0.0, 0.0), (6.0, 25.0, 0.0), (12.0, 25.0, 0.0))
    sim = D.simulate_swing(robot, 12.0, 100.0, pushes=((0.0, (1.0, 0.0, 0.0)),), hand=sched, cycle_s=None)
    X, t, tau = np.rad2deg(sim.truth[:, 3:]), sim.t, sim.tensions_n
    for a in np.arange(1.0, 11.0, 1.0):
        m = (t >= a) & (t < a + 1.0)
        target = np.interp(a + 0.5, [0.0, 6.0, 12.0], [0.0, 25.0, 25.0])
        assert np.ptp(X[m, 0]) / 2 == pytest.approx(target, abs=2.5), a
    assert np.abs(X[:, 1]).max() < 1.0
    assert tau.min() > 10.0 and tau.max() < 200.0
    hand = sim.metadata["dynamics"]["hand"]
    assert hand["force_max_n"] <= 6.0 * np.sqrt(2) + 1e-9 and hand["work_in_j"] > 1.0
    ms = sim.metadata["motion_summary"]
    assert 1.5 < ms["roll_frequency_hz"] < 1.79  # below the small-swing 1.79 Hz: the pendulum slows with amplitude
    assert ms["vertical_frequency_hz"] == pytest.approx(2 * ms["roll_frequency_hz"], rel=0.05)  # the bounce


def test_swing_schedule_scales_to_the_requested_amplitudes(robot, undamped):
    hand = _hand(robot, undamped, D.SWING_HAND_SCHEDULE, amplitude_deg=(20.0, 10.0))
    top = np.nanmax(hand.schedule[:, 1:], axis=0)
    np.testing.assert_allclose(top, [20.0, 10.0])
    base = np.array(D.SWING_HAND_SCHEDULE, dtype=float)
    np.testing.assert_allclose(hand.schedule[:, 1], base[:, 1] * 20.0 / np.nanmax(base[:, 1]))
    assert np.isnan(hand.targets(40.0)).all() and np.isfinite(hand.targets(10.0)).all()
    with pytest.raises(ValueError, match="amplitude_deg"):
        D.simulate_swing(robot, 0.1, 100.0, hand=None, amplitude_deg=(20.0, 10.0))


def test_motion_summary_of_a_known_swing():
    """A synthetic roll swing of 30 deg at 1.6 Hz with the platform origin 0.2 m below the
    pivot: amplitude, frequencies (the bounce at twice the swing's), speeds and tensions."""
    t = np.arange(0.0, 20.0, 0.001)
    a, f, L = np.deg2rad(30.0), 1.6, 0.2
    th = a * np.sin(2 * np.pi * f * t)
    thd = a * 2 * np.pi * f * np.cos(2 * np.pi * f * t)
    X = np.zeros((t.size, 6))
    X[:, 1], X[:, 2], X[:, 3] = L * np.sin(th), 0.5 + L * (1 - np.cos(th)), th
    tw = np.zeros((t.size, 6))
    tw[:, 0], tw[:, 4] = thd, L * thd  # body frame: v_P along body y
    tau = np.column_stack([40 + 50 * np.sin(2 * np.pi * f * t), np.full(t.size, 55.0)])
    tau[:, 0] = np.maximum(tau[:, 0], 0.0)
    ms = D.motion_summary(t, X, tw, tau)
    assert ms["roll_amplitude_deg"] == pytest.approx(30.0, rel=1e-4)
    assert ms["roll_frequency_hz"] == pytest.approx(f, abs=0.05)
    assert ms["vertical_frequency_hz"] == pytest.approx(2 * f, abs=0.05)
    peak = a * 2 * np.pi * f
    assert ms["angular_rate_max_deg_s"] == pytest.approx(np.rad2deg(peak), rel=1e-4)
    assert ms["angular_rate_mean_deg_s"] == pytest.approx(np.rad2deg(peak) * 2 / np.pi, rel=1e-3)
    assert ms["speed_max_mps"] == pytest.approx(L * peak, rel=1e-4)
    assert ms["tension_range_n"] == [0.0, pytest.approx(90.0, abs=1e-3)]
    assert ms["slack_share"] == pytest.approx((np.pi - 2 * np.arcsin(0.8)) / (2 * np.pi), abs=2e-3)
    assert 0.0 < ms["acceleration_p95_mps2"] < ms["acceleration_max_mps2"]
