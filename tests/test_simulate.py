"""Simulated logs: clean readings, seeding, recorded metadata, plots, accuracy vs theory."""

import numpy as np
import pytest

from cablepose.io.logs import read_log
from cablepose.models.measurements import predict
from cablepose.models.rotations import rotation_from_rpy
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import save_simulation, simulate
from cablepose.sim.statics import equilibrium_residual
from cablepose.sim.trajectories import paper_trajectory


@pytest.fixture(scope="module")
def short_path():
    return paper_trajectory(rate_hz=1.0)  # 3650 samples over the whole raster


def test_error_free_readings_equal_the_models(robot, short_path):
    sim = simulate(robot, short_path, load_errors(robot, "none"), seed=0)
    X = sim.truth
    h = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).h
    # a slack cable's encoder reads its paid-out length, longer than its straight line at the
    # pose (the raster's corners, where the commanded equilibrium would need a cable to push)
    n = robot.n_cables
    slack = sim.statics.slack_cables
    assert slack.any() and sim.metadata["slack_samples"] == int(slack.any(axis=1).sum())
    expect = h.copy()
    expect[:, :n] = np.where(slack, sim.statics.paid_out_m, h[:, :n])
    np.testing.assert_array_equal(sim.measurements, expect)
    excess = (sim.measurements[:, :n] - h[:, :n])[slack]
    assert (excess > 0).all() and excess.max() < 1e-3
    assert np.abs(equilibrium_residual(robot, X, sim.tensions_n)).max() < 1e-9
    assert (sim.tensions_n >= 0).all() and (sim.tensions_n[slack] == 0).all()
    assert sim.metadata["statics_not_converged"] == 0


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_same_seed_same_file_and_metadata(robot, short_path, tmp_path, suffix):
    errs = load_errors(robot, "realistic")
    paths = []
    for k, seed in enumerate((5, 5, 6)):
        paths.append(save_simulation(robot, simulate(robot, short_path, errs, seed=seed), tmp_path / f"s{k}{suffix}"))
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert paths[0].read_bytes() != paths[2].read_bytes()
    log = read_log(paths[0], robot)
    md = log.metadata
    assert md["seed"] == 5 and md["errors_file"].endswith("realistic.toml")
    assert "[[cables]]" in md["robot_toml"] and md["trajectory"]["kind"] == "paper_eq18"
    assert [e["kind"] for e in md["errors"]["errors"]][:3] == ["gaussian", "quantization", "quantization"]
    assert len(log) == len(short_path) and log.ground_truth is not None and log.tensions_n is not None


def test_simulation_plot(robot, short_path, tmp_path):
    from cablepose.plots import plot_simulation

    sim = simulate(robot, short_path, None)
    p = plot_simulation(sim.t, sim.truth, sim.tensions_n, tmp_path / "run.png", (10, 200))
    data = p.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_dk_error_matches_covariance_theory(robot, tmp_path):
    """Mean DK position error on Table 3 Gaussian data within 30% of E||e|| from (J^T Q^-1 J)^-1."""
    from cablepose.cli import main
    from cablepose.io.logs import read_table
    from cablepose.solvers.uncertainty import whitened_covariance

    path = tmp_path / "g.parquet"
    assert main(["simulate", "--samples", "3000", "--errors", "table3_gaussian", "--seed", "2", "--out", str(path)]) == 0
    est_path = tmp_path / "e.parquet"
    assert main(["estimate", str(path), "--sensors", "sli", "--itc", "A", "--quiet", "--out", str(est_path)]) == 0
    est = read_table(est_path)
    log = read_log(path, robot)
    ok = est["status"].isin(["itc4_residual_norm", "itc3_gradient", "itc2_step"]).to_numpy()
    assert ok.mean() > 0.99
    err = np.linalg.norm(est[["x", "y", "z"]].to_numpy() - log.ground_truth[:, :3], axis=1)[ok]
    # theory: E||e_p|| with e_p ~ N(0, R Sigma_vv R^T) at the true poses (Monte Carlo per pose)
    X = log.ground_truth[ok]
    R = rotation_from_rpy(X[:, 3:])
    pred = predict(robot, R, X[:, :3])
    cov = whitened_covariance(pred.J / robot.channel_std[:, None])
    cov_p = R @ cov[:, 3:, 3:] @ R.transpose(0, 2, 1)
    L = np.linalg.cholesky(cov_p)
    draws = np.einsum("nij,knj->kni", L, np.random.default_rng(0).standard_normal((200, len(X), 3)))
    theory = np.linalg.norm(draws, axis=-1).mean()
    assert err.mean() == pytest.approx(theory, rel=0.30)
