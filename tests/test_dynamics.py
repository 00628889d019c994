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
    sim = D.simulate_swing(robot, 1.0, 200.0, pushes=((0.2, (5.0, 5.0, 1.0)),), cycle_s=0.5)
    kicks = sim.metadata["dynamics"]["impulses"]
    assert [k[0] for k in kicks] == [0.2, 0.7]
    w = np.linalg.norm(sim.twist_body[:, :3], axis=1)
    assert w[:40].max() < 1e-9  # at rest until the first push
    assert w[41] > np.deg2rad(20.0)  # 5 deg at about 2 Hz: about 60 deg/s
    with pytest.raises(ValueError, match="three amplitudes"):
        D.simulate_swing(robot, 1.0, 100.0, pushes=((0.2, (5.0, 5.0)),))
