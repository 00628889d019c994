"""The quasi-static simulator's slack cables (issue 21): where the commanded pose's equilibrium
needs a cable to push, the truth is the pose the taut cables hold at their paid-out lengths."""

import numpy as np
import pytest

from cablepose.models.kinematics import cable_kinematics
from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.statics import tensions_at
from cablepose.sim.dynamics import simulate_regime
from cablepose.sim.statics import equilibrium_residual, settle_slack, solve_statics
from cablepose.sim.trajectories import paper_trajectory, robot_controlled


def _lengths(robot, X):
    return cable_kinematics(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=False).length_m


@pytest.fixture(scope="module")
def corner(robot):
    """The raster's first 20 s at 5 Hz: the corner (0.5, -0.5, 0.25) where cable 4 would push."""
    tr = paper_trajectory(rate_hz=5.0, duration_s=20.0)
    st = solve_statics(robot, robot_controlled(robot, tr.controlled), path_spacing_m=0.005)
    return st, settle_slack(robot, st)


def test_commanded_equilibrium_pushes_and_the_settled_pose_hangs(robot, corner):
    st, settled = corner
    assert st.converged.all() and (st.tensions_n[:, 3] < -1.0).any()  # the commanded model equilibrium
    assert settled.converged.all()
    slack = settled.slack_cables
    np.testing.assert_array_equal(slack, st.tensions_n < 0)  # cable 4 only, where it would push
    assert slack[:, 3].mean() > 0.5 and not slack[:, :3].any()
    assert (settled.tensions_n >= 0).all() and (settled.tensions_n[slack] == 0).all()
    assert np.abs(equilibrium_residual(robot, settled.xyz_rpy, settled.tensions_n)).max() < 1e-8
    L = _lengths(robot, settled.xyz_rpy)
    np.testing.assert_allclose(settled.paid_out_m, _lengths(robot, st.xyz_rpy), atol=0)
    assert np.abs((L - settled.paid_out_m)[~slack]).max() < 1e-10  # taut cables at their paid-out lengths
    excess = (settled.paid_out_m - L)[slack]
    assert (excess > 0).all() and excess.max() < 1e-3  # slack: the line shorter than the cable
    moved = settled.xyz_rpy - st.xyz_rpy
    assert np.abs(moved[slack.any(axis=1), 3]).max() > np.deg2rad(0.1)  # the truth changed
    assert np.abs(moved[:, :3]).max() < 2e-3 and np.abs(moved[:, 3:]).max() < np.deg2rad(0.5)


def test_taut_samples_are_unchanged_and_the_path_stays_continuous(robot, corner):
    st, settled = corner
    taut = ~settled.slack
    np.testing.assert_array_equal(settled.xyz_rpy[taut], st.xyz_rpy[taut])
    np.testing.assert_array_equal(settled.tensions_n[taut], st.tensions_n[taut])
    # where cable 4's commanded tension crosses 0 the settled pose joins the commanded one
    step = np.abs(np.diff(settled.xyz_rpy, axis=0))
    ref = np.abs(np.diff(st.xyz_rpy, axis=0))
    assert (step[:, 3:] <= ref[:, 3:].max(axis=0) + np.deg2rad(0.01)).all()


def test_quasi_static_truth_is_an_equilibrium_of_the_estimators_model(robot):
    """The estimators' statics (models.statics.tensions_at) at the simulated truth: every
    tension >= 0 and nothing left unbalanced. Before, cable 4 held -2.5 to 0 N on most rows."""
    sim = simulate_regime(robot, "quasi_static", duration_s=20.0, rate_hz=5.0)
    tau, resid = tensions_at(robot, sim.truth)
    assert sim.metadata["slack_samples"] > 0.5 * len(sim)
    assert tau.min() > -1e-7 and np.abs(resid).max() < 1e-8
    np.testing.assert_allclose(tau, sim.tensions_n, atol=1e-7)


def test_slack_false_keeps_the_commanded_equilibrium(robot):
    """``simulate(..., slack=False)``: the commanded equilibrium as the truth, pushing cable and
    all (a force the estimators' model lacks, for tests of that model error)."""
    from cablepose.sim.simulate import simulate

    tr = paper_trajectory(rate_hz=2.0, duration_s=20.0)
    settled, pushing = simulate(robot, tr, None), simulate(robot, tr, None, slack=False)
    st = solve_statics(robot, robot_controlled(robot, tr.controlled), path_spacing_m=0.005)
    np.testing.assert_array_equal(pushing.truth, st.xyz_rpy)
    assert pushing.tensions_n[:, 3].min() < -1.0 and pushing.metadata["slack_samples"] == settled.metadata["slack_samples"]
    assert settled.tensions_n.min() >= 0 and np.abs(settled.truth - pushing.truth).max() > 1e-4


def test_cli_truth_option_selects_the_commanded_equilibrium(tmp_path):
    """``cablepose simulate --truth commanded`` writes the commanded equilibrium (pushing cable and
    all) and the default the settled pose: they differ where cable 4 would push."""
    import pandas as pd

    from cablepose.cli import main

    out = {}
    for truth in ("settled", "commanded"):
        path = tmp_path / f"{truth}.csv"
        assert main(["simulate", "--trajectory", "paper", "--rate", "5", "--duration", "20", "--errors", "none",
                     "--truth", truth, "--quiet", "--out", str(path)]) == 0
        out[truth] = pd.read_csv(path)
    cols = [c for c in out["settled"].columns if c.startswith("gt_")]
    assert cols
    diff = (out["settled"][cols] - out["commanded"][cols]).abs().to_numpy()
    assert diff.max() > 1e-4 and (diff.max(axis=1) == 0).any()
