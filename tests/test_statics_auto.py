"""``statics = "auto"`` (issue 21): the statics rows with each row's inertial wrench from the
motion its neighbours' readings show (models.statics.statics_motion_sigmas), their per-row noise
through the numpy model, the compiled kernel and the factor, and the option's values."""

import argparse
import dataclasses

import gtsam
import numpy as np
import pytest

from cablepose.config import Config
from cablepose.errors import OptionError
from cablepose.factors import StaticsFactor
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy
from cablepose.models.statics import (
    GRAVITY_MPS2,
    channel_accelerations,
    statics_motion_sigmas,
    statics_residual,
    statics_sigmas,
)

from conftest import noisy_readings, numerical_jacobian, random_workspace_poses

G = float(np.linalg.norm(GRAVITY_MPS2))


def _log(robot, N=301, dt=0.01):
    """A constant reading on every channel (a platform at rest), times t."""
    t = dt * np.arange(N)
    Z = np.tile(np.r_[np.full(robot.n_cables, 1.5), np.full(robot.n_cables, 0.2), 0.01, -0.02, 0.3], (N, 1))
    return t, Z


def test_at_rest_the_noise_is_the_declared_one(robot):
    t, Z = _log(robot, N=401)
    S = statics_motion_sigmas(robot, t, Z)
    base = statics_sigmas(robot)
    assert S.shape == (len(t), 6)
    assert (S >= base * (1 - 1e-12)).all()
    # what the readings cannot rule out (the 1 s fits' noise: the noisiest swivel, 0.62 deg, times
    # its 1.5 m cable) adds 12 % to the force std away from the log's ends (one-sided fits there,
    # and the 0.5 s envelope)
    inner = slice(160, -160)
    assert (S[inner, :3] <= 1.13 * base[:3]).all() and (S[inner, 3:5] <= 1.01 * base[3:5]).all()
    # on a 2 s-step log (a slow raster) nothing
    t2 = 2.0 * np.arange(len(t))
    assert (statics_motion_sigmas(robot, t2, Z)[5:-5] <= 1.01 * base).all()


def test_a_constant_acceleration_is_the_force_std(robot):
    """A length read as l0 + a t^2 / 2 (a = 0.5 m/s^2 along that cable, exact quadratic): its
    fitted second derivative is a, and the force rows' std is hypot(declared, a / |g|); the moment
    rows add |r_G| a / |g| (no attitude channel: alpha from a over the smallest attachment radius)."""
    t, Z = _log(robot)
    n_att = 2 * robot.n_cables
    Z[:, n_att:] = np.nan  # no attitude channels
    a = 0.5
    Z[:, 1] = 1.2 + 0.5 * a * t**2
    acc = channel_accelerations(robot, t, Z)
    np.testing.assert_allclose(acc[:, 1], a, rtol=1e-6)
    assert np.isnan(acc[:, n_att:]).all()
    S = statics_motion_sigmas(robot, t, Z)
    base = statics_sigmas(robot)
    np.testing.assert_allclose(S[:, 0], np.hypot(base[0], a / G), rtol=1e-6)
    r_att = np.min(np.linalg.norm(robot.attachments_m, axis=1))
    i_m = np.max(np.linalg.eigvalsh(robot.inertia_kg_m2)) / robot.mass_kg
    moment = (np.linalg.norm(robot.center_of_mass_m) * a + i_m * a / r_att) / G
    np.testing.assert_allclose(S[:, 3], np.hypot(base[3], moment), rtol=1e-6)


def test_a_swing_seen_by_the_attitude_inflates_force_and_moment(robot):
    """A 1 Hz roll oscillation of 2 deg (locked lengths: they show nothing): the force std follows
    alpha times the cable length, the moment std I/m alpha; both far above the declared level at
    the turning points, and back to it at rest."""
    t, Z = _log(robot, N=601)
    w = 2 * np.pi
    amp = np.deg2rad(2.0)
    Z[:300, 2 * robot.n_cables] = 0.01 + amp * np.sin(w * t[:300])
    S = statics_motion_sigmas(robot, t, Z)
    base = statics_sigmas(robot)
    peak = np.argmin(np.abs(t - 0.25))  # sin at its maximum: |alpha| = amp w^2
    alpha = amp * w**2
    assert S[peak, 0] > 0.5 * alpha * 1.5 / G  # the lever is the lengths' 1.5 m
    assert S[peak, 0] > 20 * base[0]
    rest = statics_motion_sigmas(robot, *_log(robot, N=601))
    # 1.5 s after the swing stopped (beyond the 1 s fits): as at rest
    np.testing.assert_allclose(S[-150:-100], rest[-150:-100], rtol=1e-9)


def test_a_sparse_attitude_is_fitted_on_its_own_readings(robot):
    """1 kHz lengths and swivels, the AHRS at 100 Hz (NaN between): the attitude's fits use its
    own readings, and every row gets the nearer reading's value."""
    t, Z = _log(robot, N=3001, dt=0.001)
    att = slice(2 * robot.n_cables, None)
    roll = 0.01 + np.deg2rad(2.0) * np.sin(2 * np.pi * t)
    Z[:, 2 * robot.n_cables] = roll
    sparse = Z.copy()
    sparse[np.arange(len(t)) % 10 != 0, att] = np.nan
    a_sparse = channel_accelerations(robot, t, sparse)
    a_full = channel_accelerations(robot, t[::10], Z[::10])
    np.testing.assert_allclose(a_sparse[::10, att], a_full[:, att], rtol=1e-9)
    assert np.isfinite(a_sparse[:, att]).all()


def test_the_envelope_spreads_a_pulse_over_half_a_second(robot):
    """A 0.1 s acceleration burst on one length: rows within MOTION_ENVELOPE_S of it carry its
    bound, rows 1.6 s away (beyond the 1 s fits and the envelope) the at-rest noise."""
    from cablepose.models.statics import MOTION_ENVELOPE_S

    t, Z = _log(robot, N=601)
    burst = (t >= 2.95) & (t < 3.05)
    Z[:, 0] += np.where(burst, 0.02 * np.sin(np.pi * (t - 2.95) / 0.1) ** 2, 0.0)
    S = statics_motion_sigmas(robot, t, Z)
    rest = statics_motion_sigmas(robot, *_log(robot, N=601))
    near = np.abs(t - 3.0) <= MOTION_ENVELOPE_S
    assert (S[near, 0] >= S[np.argmin(np.abs(t - 3.0)), 0] * (1 - 1e-12)).all()
    assert S[near, 0].min() > 10 * rest[near, 0].max()
    far = np.abs(t - 3.0) >= 1.6
    np.testing.assert_allclose(S[far], rest[far], rtol=1e-9)


def test_rows_without_usable_channels_have_no_statics(robot):
    t, Z = _log(robot, N=20)
    Z[:] = np.nan
    assert np.isinf(statics_motion_sigmas(robot, t, Z)).all()


def test_per_row_sigmas_scale_the_rows_and_keep_the_jacobian(robot):
    rng = np.random.default_rng(3)
    X = random_workspace_poses(rng, 5)
    R = rotation_from_rpy(X[:, 3:])
    base = statics_sigmas(robot)
    ref = statics_residual(robot, R, X[:, :3])
    same = statics_residual(robot, R, X[:, :3], sigmas=np.tile(base, (5, 1)))
    np.testing.assert_allclose(same.residual, ref.residual, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(same.jacobian, ref.jacobian, rtol=1e-12, atol=1e-12)
    # an isotropic factor k on every row's std: the weighted least squares is unchanged, the
    # projected residual and the penalty divide by k
    k = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    sc = statics_residual(robot, R, X[:, :3], sigmas=base[None] * k[:, None])
    np.testing.assert_allclose(sc.residual, ref.residual / k[:, None], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sc.tensions_n, ref.tensions_n, rtol=1e-9)
    sig = base * np.array([30.0, 30.0, 30.0, 5.0, 5.0, 2.0])
    for x in X:
        T = pose_from_xyz_rpy(x)

        def f(P, sig=sig):
            M = P.matrix()
            return statics_residual(robot, M[None, :3, :3], M[None, :3, 3], jacobians=False, sigmas=sig).residual[0]

        M = T.matrix()
        J = statics_residual(robot, M[None, :3, :3], M[None, :3, 3], sigmas=sig).jacobian[0]
        Jn = numerical_jacobian(f, T)
        np.testing.assert_allclose(J, Jn, atol=1e-6 * max(1.0, np.abs(Jn).max()))


def test_compiled_and_factor_with_sigmas_equal_numpy(robot):
    from cablepose.solvers.kernels import available, statics_constants, statics_constants_with, statics_model_one

    sig = statics_sigmas(robot) * np.array([12.0, 12.0, 12.0, 3.0, 3.0, 1.5])
    x = np.array([-0.2, 0.3, 0.7, 0.05, -0.04, 0.3])
    T = pose_from_xyz_rpy(x)
    M = T.matrix()
    ref = statics_residual(robot, M[None, :3, :3], M[None, :3, 3], sigmas=sig)
    f = StaticsFactor(3, robot, sigmas=sig)
    values = gtsam.Values()
    values.insert(3, T)
    np.testing.assert_allclose(f.unwhitenedError(values), ref.residual[0], rtol=1e-12)
    if available():
        ok, e, J, tau = statics_model_one(robot, M[:3, :3], M[:3, 3],
                                          statics_constants_with(statics_constants(robot), sig))
        assert ok
        np.testing.assert_allclose(e, ref.residual[0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(J, ref.jacobian[0], rtol=1e-8, atol=1e-8 * np.abs(ref.jacobian[0]).max())


def test_statics_option_values():
    assert Config().trust.statics == "auto"
    assert Config.from_mapping({"statics": True}).trust.statics == "on"
    assert Config.from_mapping({"statics": False}).trust.statics == "off"
    assert Config.from_mapping({"statics": "off"}).trust.statics == "off"
    with pytest.raises(OptionError, match="statics"):
        Config.from_mapping({"statics": "sometimes"})


def test_cli_statics_flags():
    from cablepose.cli.estimate import add_trust_options

    p = argparse.ArgumentParser()
    add_trust_options(p)
    assert p.parse_args([]).statics == "auto"
    assert p.parse_args(["--statics"]).statics == "on"
    assert p.parse_args(["--no-statics"]).statics == "off"


def test_auto_setting_per_robot_and_mode(robot):
    from cablepose.pipeline import statics_setting

    cfg = Config()
    assert statics_setting(cfg, robot) == (True, True)
    assert statics_setting(dataclasses.replace(cfg, mode="window"), robot) == (False, False)
    # batch keeps its speed where lengths and swivels solve it; si needs statics to be solved at all
    assert statics_setting(dataclasses.replace(cfg, mode="batch"), robot) == (False, False)
    assert statics_setting(Config.from_mapping({"mode": "batch", "sensors": "si"}), robot) == (True, True)
    assert statics_setting(Config.from_mapping({"mode": "batch", "statics": True}), robot) == (True, False)
    assert statics_setting(Config.from_mapping({"statics": True}), robot) == (True, False)
    assert statics_setting(Config.from_mapping({"statics": False}), robot) == (False, False)
    # auto: the sets with swivels only (measured: li lost on the swing with a centre-of-mass error)
    assert statics_setting(Config.from_mapping({"sensors": "sl"}), robot) == (True, True)
    assert statics_setting(Config.from_mapping({"sensors": "si"}), robot) == (True, True)
    assert statics_setting(Config.from_mapping({"sensors": "li"}), robot) == (False, False)
    assert statics_setting(Config.from_mapping({"sensors": "li", "statics": True}), robot) == (True, False)
    assert statics_setting(Config.from_mapping({"tensions": True}), robot) == (False, False)


def test_auto_is_off_on_a_fully_constrained_robot_and_in_window():
    """auto never refuses: an 8-cable robot and mode window run without statics rows (``on``
    still refuses both)."""
    from cablepose.models.robot import default_robot_path, load_robot
    from cablepose.pipeline import _check_physics, statics_setting

    eight = load_robot(default_robot_path().with_name("cogiro_8cable.toml"))
    assert statics_setting(Config(), eight) == (False, False)
    _check_physics(eight, Config())
    with pytest.raises(OptionError):
        _check_physics(eight, Config.from_mapping({"statics": True}))
    four = load_robot()
    _check_physics(four, Config.from_mapping({"mode": "window"}))
    with pytest.raises(OptionError, match="window"):
        _check_physics(four, Config.from_mapping({"mode": "window", "statics": True}))


def _noisy_motion_log(robot, N=1500, dt=0.001, seed=3):
    """Channels moving (a swing-like oscillation and a ramp) with reading noise, a sparse attitude
    (every 10th row) and gaps: the motion fits' input on a 1 kHz log with a 100 Hz AHRS."""
    rng = np.random.default_rng(seed)
    t = dt * np.arange(N) + 1e-5 * rng.standard_normal(N)  # jittered stamps
    t.sort()
    n = robot.n_cables
    Z = np.empty((N, robot.n_channels))
    for i in range(n):
        Z[:, i] = 1.5 + 0.05 * np.sin(2.0 * np.pi * (0.7 + 0.1 * i) * t) + 1e-4 * rng.standard_normal(N)
        Z[:, n + i] = 0.2 + 0.1 * t**2 + 5e-3 * rng.standard_normal(N)
    Z[:, 2 * n:] = np.array([0.01, -0.02, 3.1]) + 0.05 * np.sin(2.0 * np.pi * 1.3 * t)[:, None] \
        + 1e-3 * rng.standard_normal((N, 3))
    Z[:, 2 * n + 2] = np.mod(Z[:, 2 * n + 2] + 3 * t + np.pi, 2 * np.pi) - np.pi  # yaw wraps
    Z[np.arange(N) % 10 != 0, 2 * n:] = np.nan  # the AHRS at a tenth of the rate
    Z[200:260, 1] = np.nan  # a length dropout
    Z[900:903, n + 2] = np.nan
    return t, Z


def test_compiled_motion_fits_equal_the_numpy_reference(robot):
    """The compiled local quadratic fits (kernels.second_derivative_rows) give the numpy
    reference's second derivatives, stds, accelerations and statics std to rounding, with gaps,
    a sparse attitude, wrapped angles, jittered stamps and the log's ends (one-sided fits)."""
    pytest.importorskip("numba")
    import cablepose.solvers.kernels  # noqa: F401 - registers the compiled fits
    from cablepose.models import statics as st

    assert st.compiled_second_derivative is not None
    t, Z = _noisy_motion_log(robot)
    for half, stride in ((2, 1), (100, 8), (333, 27), (1000, 83)):
        for z in (Z[:, 0], np.where(np.arange(len(t)) % 7 == 3, np.nan, Z[:, 0])):
            a = st._local_second_derivative(t, z, half, stride)
            b = st.compiled_second_derivative(t, z, half, stride, st._fit_scale(t, half, stride))
            for x, y in zip(a, b):
                assert np.array_equal(np.isfinite(x), np.isfinite(y))
                fin = np.isfinite(x)
                assert fin.any()
                np.testing.assert_allclose(y[fin], x[fin], rtol=1e-9, atol=1e-12 * np.abs(x[fin]).max())
    A = channel_accelerations(robot, t, Z, kernel="numpy")
    B = channel_accelerations(robot, t, Z, kernel="numba")
    assert np.array_equal(np.isnan(A), np.isnan(B))
    np.testing.assert_allclose(B, A, rtol=1e-12)
    S0 = statics_motion_sigmas(robot, t, Z, kernel="numpy")
    S1 = statics_motion_sigmas(robot, t, Z)  # default: the compiled fits
    np.testing.assert_allclose(S1, S0, rtol=1e-12)
    assert (S0 > 1.5 * statics_sigmas(robot)).any()  # the log does move: the fits matter
    with pytest.raises(ValueError, match="kernel"):
        statics_motion_sigmas(robot, t, Z, kernel="fortran")


def test_solve_statics_chi2_is_the_conflict_test(robot):
    """The chi-square of the statics rows the compiled solve returns is statics_conflict's at its
    solution (the same compiled model at the same pose), and a row the gate refuses is solved
    again without statics rows and flagged, as before."""
    pytest.importorskip("numba")
    from cablepose.models.measurements import predict
    from cablepose.solvers import dk
    from cablepose.solvers.termination import set_b

    term = set_b(robot, 3.0)
    X = random_workspace_poses(np.random.default_rng(5), 12)
    pred = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3])
    sig = statics_sigmas(robot)
    seen = 0
    for i in range(len(X)):
        z = np.array(pred.h[i])
        used = np.isfinite(z)
        start = pose_from_xyz_rpy(X[i] + np.r_[0.02, -0.01, 0.03, 0.01, 0.02, -0.02])
        for s in (sig, 4.0 * sig):
            res, chi2 = dk._solve_compiled_statics(robot, z, start, term, used, True, s)
            if not res.status.has_pose:
                continue
            seen += 1
            assert chi2 == pytest.approx(dk.statics_conflict(robot, res.world_T_platform, s), rel=1e-12, abs=1e-300)
    assert seen >= 12
    # a pose far from equilibrium (readings of a tilted platform): conflict, re-solved without
    i = 0
    tilted = X[i] + np.r_[0, 0, 0, 0.35, 0, 0]
    z = np.array(predict(robot, rotation_from_rpy(tilted[None, 3:]), tilted[None, :3]).h[0])
    res = dk.solve_sample(robot, z, pose_from_xyz_rpy(tilted), term, statics=True, statics_sigma=sig)
    assert "statics_conflict" in res.flags.split(";")
    assert np.abs(res.xyz_rpy[:3] - tilted[:3]).max() < 0.005 and np.abs(res.xyz_rpy[3:] - tilted[3:]).max() < 0.01


def test_compiled_honest_std_with_statics_equals_numpy(robot):
    """The honest std's covariance with the statics rows (leverage.statics_covariance_rows) is
    the numpy reference's to rounding: rows with and without statics rows, per-row and declared
    sigmas, missing channels, a row without a pose."""
    pytest.importorskip("numba")
    from cablepose.solvers.honest import _statics_covariance

    X = random_workspace_poses(np.random.default_rng(8), 40)
    X[7] = np.nan
    m = robot.n_channels
    used = np.ones((len(X), m), dtype=bool)
    used[::3, 2 * robot.n_cables:] = False  # no attitude: the statics rows carry the tilt
    used[1::5, :robot.n_cables] = False
    factors = np.linspace(1.0, 1.6, m)
    sig = np.tile(statics_sigmas(robot), (len(X), 1)) * np.linspace(1.0, 30.0, len(X))[:, None]
    sig[::4] = np.inf  # rows solved without statics rows
    for s in (sig, None):
        ref = _statics_covariance(robot, X, used, factors, s, kernel="numpy")
        got = _statics_covariance(robot, X, used, factors, s, kernel="numba")
        if s is sig:
            got_sig = got
        assert np.array_equal(np.isnan(ref), np.isnan(got))
        fin = np.isfinite(ref).all(axis=(1, 2))
        assert fin.sum() >= 30
        scale = np.abs(ref[fin]).max(axis=(1, 2))[:, None, None]
        assert (np.abs(got[fin] - ref[fin]) <= 1e-10 * scale).all()
    # the statics rows add information where the readings lack the attitude (without them some of
    # those rows have no covariance at all: rank deficient)
    plain = _statics_covariance(robot, X, used, factors, np.full_like(sig, np.inf), kernel="numba")
    rows = np.flatnonzero(np.isfinite(sig).all(axis=1) & ~used[:, -1] & np.isfinite(X).all(axis=1))
    with_st = np.trace(got_sig[rows], axis1=1, axis2=2)
    without = np.trace(plain[rows], axis1=1, axis2=2)
    assert rows.size and np.isfinite(with_st).all() and not (with_st >= without).any()


def _still_or_swinging(robot, rate_hz, seed, duration_s=20.0, swing=None, ahrs_hz=100.0):
    """A platform at rest read with white noise of the declared sigmas at ``rate_hz`` (the AHRS
    at ``ahrs_hz``: NaN between its readings); ``swing`` = (t0, t1, amplitude_deg, hz): every
    swivel and the roll swing sinusoidally between t0 and t1 (a lateral acceleration of amplitude
    deg2rad(amplitude) (2 pi hz)^2 times the 1.5 m cables)."""
    t = np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz
    _, Z = _log(robot, N=len(t))
    n = robot.n_cables
    if swing is not None:
        t0, t1, amp, hz = swing
        on = (t >= t0) & (t < t1)
        wave = np.where(on, np.deg2rad(amp) * np.sin(2 * np.pi * hz * (t - t0)), 0.0)
        Z[:, n:2 * n] += wave[:, None]
        Z[:, 2 * n] += wave
    Z = noisy_readings(robot, Z, seed)
    step = int(round(rate_hz / ahrs_hz))
    Z[np.arange(len(t)) % step != 0, 2 * n:] = np.nan
    return t, Z


def test_fast_channels_are_fitted_on_their_10_ms_bin_means(robot):
    """A 1 kHz channel's motion fits are those of the means of its readings over 10 ms bins (its
    readings at 100 Hz): every reading gets its bin's value; a dropout leaves its bins empty (no
    bin spans it) and a 100 Hz channel is not binned."""
    from cablepose.models.statics import MOTION_STEP_S, _binned

    t, Z = _still_or_swinging(robot, 1000.0, 11, duration_s=6.0, swing=(1.0, 4.0, 1.0, 1.5), ahrs_hz=100.0)
    t = t[:-1]
    Z = Z[:-1]
    b = int(round(MOTION_STEP_S * 1000.0))
    tb = t.reshape(-1, b).mean(axis=1)
    Zb = Z[:, :2 * robot.n_cables].reshape(-1, b, 2 * robot.n_cables).mean(axis=1)
    A = channel_accelerations(robot, t, Z)
    Ab = channel_accelerations(robot, tb, np.c_[Zb, np.full((len(tb), 3), np.nan)])
    for j in range(2 * robot.n_cables):
        np.testing.assert_allclose(A[:, j], np.repeat(Ab[:, j], b), rtol=1e-9, atol=1e-12)
    # the attitude (100 Hz) is fitted on its own readings, unbinned
    att = 2 * robot.n_cables
    np.testing.assert_allclose(A[::10, att], channel_accelerations(robot, t[::10], Z[::10])[:, att], rtol=1e-12)
    # a 35 ms dropout: no bin holds readings from both sides
    keep = (t < 2.0) | (t >= 2.035)
    tg, which = t[keep], _binned(t[keep], Z[keep, 0])[2]
    span = np.array([np.ptp(tg[which == k]) for k in range(which.max() + 1)])
    assert span.max() < MOTION_STEP_S
    tt, zz, w = _binned(t[::10], Z[::10, 0])
    assert np.array_equal(tt, t[::10]) and np.array_equal(w, np.arange(len(tt)))


@pytest.mark.parametrize("rate_hz, ahrs_hz", [(100.0, 100.0), (1000.0, 100.0), (1000.0, 10.0)])
def test_a_still_platform_keeps_its_statics_rows_at_any_rate(robot, rate_hz, ahrs_hz):
    """Noise alone is no motion: a platform at rest read with the declared white noise keeps
    the statics rows on (nearly) every row, at 100 Hz and at 1 kHz with a 100 Hz or 10 Hz AHRS
    (3-std tests on every fit marked 36-47% of such rows moving at 100 Hz and 89-99% at 1 kHz)."""
    from cablepose.models.statics import statics_rows_worth
    from cablepose.solvers.dk import measurement_matrix_mask

    t, Z = _still_or_swinging(robot, rate_hz, 5, ahrs_hz=ahrs_hz)
    for sens in ("sl", "sli"):
        S = statics_motion_sigmas(robot, t, measurement_matrix_mask(robot, Z, sens))
        kept = statics_rows_worth(robot, S)
        assert kept.mean() >= 0.99, (sens, kept.mean())


@pytest.mark.parametrize("amp_deg", [1.0, 5.0])
def test_a_swing_is_inflated_at_100_hz_and_at_1_khz(robot, amp_deg):
    """A 1.5 Hz swing of the swivels and the roll (1 deg: 2.3 m/s^2 sideways; 5 deg: 11.6 m/s^2)
    from 5 s to 10 s of a still log, at 100 Hz and at 1 kHz (AHRS 100 Hz): at both rates every
    swinging row's force std covers at least a third of the swing's acceleration, the big swing's
    rows all skip the statics rows, and the still rows 1.6 s away keep them."""
    from cablepose.models.statics import statics_rows_worth
    from cablepose.solvers.dk import measurement_matrix_mask

    hz = 1.5
    a_swing = np.deg2rad(amp_deg) * (2 * np.pi * hz) ** 2 * 1.5
    for rate in (100.0, 1000.0):
        t, Z = _still_or_swinging(robot, rate, 9, duration_s=15.0, swing=(5.0, 10.0, amp_deg, hz))
        swinging = (t >= 5.0) & (t < 10.0)
        still = (t < 3.4) | (t >= 11.6)
        for sens in ("sl", "sli"):
            S = statics_motion_sigmas(robot, t, measurement_matrix_mask(robot, Z, sens))
            k = statics_rows_worth(robot, S)
            assert k[still].mean() >= 0.97, (rate, sens)
            assert (S[swinging, 0] * G >= a_swing / 3).all(), (rate, sens)
            if amp_deg >= 5.0:
                assert not k[swinging].any(), (rate, sens)
