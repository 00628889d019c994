"""Sensor error models: statistics against their parameters, seeding, configuration errors."""

import numpy as np
import pytest

from cablepose.sim.errors import ErrorConfigError, apply_errors, errors_from_dict, load_errors

N = 200_000
T = np.arange(N) * 0.01


def _clean(robot):
    rng = np.random.default_rng(0)
    Z = np.empty((N, 11))
    Z[:, :4] = rng.uniform(1.5, 2.5, (N, 4))
    Z[:, 4:] = rng.uniform(-0.8, 0.8, (N, 7))
    return Z


def _apply(robot, entries, seed=3, tensions=None, clean=None):
    cfg = errors_from_dict(robot, {"errors": entries}, "test.toml")
    clean = _clean(robot) if clean is None else clean
    return clean, apply_errors(robot, cfg, T, clean, tensions, seed)


def test_gaussian_std_matches_table3(robot):
    clean, Z = _apply(robot, [{"kind": "gaussian", "channels": "all"}])
    e = Z - clean
    np.testing.assert_allclose(e.std(axis=0), robot.channel_std, rtol=0.01)
    assert np.all(np.abs(e.mean(axis=0)) < 5 * robot.channel_std / np.sqrt(N))


def test_gaussian_explicit_std_and_scale(robot):
    clean, Z = _apply(robot, [{"kind": "gaussian", "channels": ["l1", "yaw"], "std_m": 0.002, "std_deg": 1.0, "scale": 2.0}])
    e = Z - clean
    assert e[:, 0].std() == pytest.approx(0.004, rel=0.01)
    assert e[:, 10].std() == pytest.approx(np.deg2rad(2.0), rel=0.01)
    assert np.all(e[:, 1:10] == 0)


def test_uniform_bounds_and_std(robot):
    clean, Z = _apply(robot, [{"kind": "uniform", "channels": "lengths", "bound_m": 0.04},
                              {"kind": "uniform", "channels": ["roll", "pitch"], "bound_deg": 1.0}])
    e = Z - clean
    assert np.abs(e[:, :4]).max() <= 0.04 and np.abs(e[:, :4]).max() > 0.0399
    np.testing.assert_allclose(e[:, :4].std(axis=0), 0.04 / np.sqrt(3), rtol=0.01)
    np.testing.assert_allclose(e[:, 8:10].std(axis=0), np.deg2rad(1) / np.sqrt(3), rtol=0.01)
    assert np.all(e[:, 4:8] == 0) and np.all(e[:, 10] == 0)


def test_quantization_steps(robot):
    clean, Z = _apply(robot, [{"kind": "quantization", "channels": "lengths", "motor_step_deg": 0.1, "drum_radius_m": 0.03},
                              {"kind": "quantization", "channels": "swivels", "step_deg": 0.02}])
    step_l = 0.03 * np.deg2rad(0.1)
    q = Z[:, :4] / step_l
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    assert np.abs(Z[:, :4] - clean[:, :4]).max() <= step_l / 2 + 1e-15
    np.testing.assert_allclose((Z[:, :4] - clean[:, :4]).std(), step_l / np.sqrt(12), rtol=0.01)
    step_s = np.deg2rad(0.02)
    assert np.abs(Z[:, 4:8] - clean[:, 4:8]).max() <= step_s / 2 + 1e-15


def test_offsets_biases_and_drift(robot):
    clean, Z = _apply(robot, [{"kind": "offset", "channels": ["yaw"], "value_deg": 0.5, "drift_deg_per_s": 0.001},
                              {"kind": "offset", "channels": "lengths", "random_std_m": 0.01}])
    np.testing.assert_allclose(Z[:, 10] - clean[:, 10], np.deg2rad(0.5 + 0.001 * T), atol=1e-12)
    e = Z[:, :4] - clean[:, :4]
    np.testing.assert_allclose(e, np.broadcast_to(e[0], e.shape), atol=1e-12)  # one unknown zero per encoder
    assert np.all(e[0] != 0) and np.all(np.abs(e[0]) < 0.05)


def test_swivel_stiction_lags_only_at_low_tension(robot):
    clean = _clean(robot)
    clean[:, 4] = 0.3 * np.sin(T / 50)  # a slowly swinging pulley
    tau = np.full((N, 4), 50.0)
    low = (T > 100) & (T < 300)
    tau[low, 0] = 5.0
    _, Z = _apply(robot, [{"kind": "stiction", "channels": "swivels", "tension_threshold_n": 20, "breakaway_deg": 2.0}],
                  tensions=tau, clean=clean)
    lag = Z[:, 4] - clean[:, 4]
    assert np.all(lag[~low] == 0)
    assert np.abs(lag[low]).max() == pytest.approx(np.deg2rad(2.0), rel=1e-9)
    assert np.all(np.abs(lag[low]) <= np.deg2rad(2.0) + 1e-15)
    np.testing.assert_array_equal(Z[:, 5:8], clean[:, 5:8])
    _, Zs = _apply(robot, [{"kind": "stiction", "channels": ["sigma1"], "tension_threshold_n": 20}], tensions=tau, clean=clean)
    first = np.flatnonzero(low)[0]
    assert np.all(Zs[low, 4] == clean[first - 1, 4])  # stuck until the tension rises


def test_spikes_rate_and_magnitude(robot):
    clean, Z = _apply(robot, [{"kind": "spikes", "channels": "swivels", "rate_hz": 0.5, "magnitude_deg": 3.0}])
    e = Z[:, 4:8] - clean[:, 4:8]
    hits = e != 0
    expected = 0.5 * 0.01 * N
    assert np.all(np.abs(hits.sum(axis=0) - expected) < 5 * np.sqrt(expected))
    np.testing.assert_allclose(np.abs(e[hits]), np.deg2rad(3.0), rtol=1e-9)


def test_dropouts_fraction(robot):
    clean, Z = _apply(robot, [{"kind": "dropouts", "channels": "attitude", "rate_hz": 0.05, "mean_duration_s": 0.5}])
    frac = np.isnan(Z[:, 8:]).mean(axis=0)
    assert np.all(np.abs(frac - 0.05 * 0.5) < 0.25 * 0.05 * 0.5)
    assert not np.isnan(Z[:, :8]).any()
    runs = np.diff(np.r_[0, np.isnan(Z[:, 8]).astype(int), 0])
    lengths = np.flatnonzero(runs == -1) - np.flatnonzero(runs == 1)
    assert lengths.mean() == pytest.approx(50, rel=0.25)


def test_same_seed_same_readings_other_seed_differs(robot):
    entries = [{"kind": "gaussian", "channels": "all"}, {"kind": "spikes", "channels": "all", "rate_hz": 1.0,
               "magnitude_m": 0.01, "magnitude_deg": 1.0}]
    _, a = _apply(robot, entries, seed=11)
    _, b = _apply(robot, entries, seed=11)
    _, c = _apply(robot, entries, seed=12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_no_errors_means_model_values(robot):
    cfg = load_errors(robot, "none")
    clean = _clean(robot)
    np.testing.assert_array_equal(apply_errors(robot, cfg, T, clean, None, 0), clean)


@pytest.mark.parametrize(
    "entry,needle",
    [
        ({"kind": "laser"}, "errors[0].kind: unknown kind 'laser'"),
        ({"kind": "uniform", "channels": "lengths"}, "errors[0]: missing 'bound_m'"),
        ({"kind": "uniform", "channels": "lengths", "bound_deg": 1.0}, "bound_deg: given, but no selected channel"),
        ({"kind": "gaussian", "channels": ["l9"]}, "unknown channel 'l9'"),
        ({"kind": "stiction", "channels": "lengths", "tension_threshold_n": 10}, "swivel channels only"),
        ({"kind": "spikes", "channels": "all", "rate": 1}, "unknown key(s) ['rate']"),
        ({"kind": "gaussian", "channels": "lengths", "std_m": [0.1, 0.2]}, "one per selected channel (4)"),
    ],
)
def test_configuration_errors_name_entry_and_key(robot, entry, needle):
    with pytest.raises(ErrorConfigError) as exc:
        errors_from_dict(robot, {"errors": [entry]}, "cfg.toml")
    assert "cfg.toml" in str(exc.value) and needle in str(exc.value)


def test_shipped_configurations_load(robot):
    for name in ("table3_gaussian", "realistic", "appendix_uniform", "none"):
        cfg = load_errors(robot, name)
        assert cfg.source.endswith(f"{name}.toml")
    with pytest.raises(ErrorConfigError, match="no shipped"):
        load_errors(robot, "bogus")
