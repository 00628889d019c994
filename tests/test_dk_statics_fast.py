"""The per-sample statics solve's one-call path (issue 19's speed): the compiled solve with the
statics rows, its conflict gate and the re-solve without them in one kernel call
(``dk._solve_compiled_statics_gated``) give exactly what the reference path gives (the statics
solve, ``statics_conflict`` at its solution, the plain solve from there, ``_statics_only``), on
rows that pass the gate, rows it refuses, rows with missing channels and rows without a pose."""

from dataclasses import replace

import numpy as np
import pytest

from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy
from cablepose.models.statics import statics_sigmas

from conftest import random_workspace_poses

FIELDS = ("status", "iterations", "xyz_rpy", "residuals", "cost", "grad_norm", "step_norm", "covariance",
          "condition", "used", "message", "flags")


def _reference(robot, z, initial, term, used, covariance, sig):
    """The reference path: the statics solve, the gate on statics_conflict (a separate evaluation
    at its solution), the plain solve from that solution, the statics-only test."""
    from cablepose.solvers import dk

    res, _ = dk._solve_compiled_statics(robot, z, initial, term, used, covariance, sig)
    if res.status.has_pose and dk.statics_conflict(robot, res.world_T_platform, sig) > dk._statics_gate(robot):
        plain = dk._solve_compiled(robot, z, res.world_T_platform, term, used, covariance)
        msg = "statics rows dropped: the readings disagree with the static equilibrium"
        return replace(plain, flags=dk.add_flag(plain.flags, "statics_conflict"),
                       message=f"{plain.message}; {msg}" if plain.message else msg)
    return dk._statics_only(robot, z, res, term, used)


def _same(a, b):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f)
        elif isinstance(x, float) and np.isnan(x):
            assert np.isnan(y), f
        else:
            assert x == y, f
    pa, pb = a.world_T_platform, b.world_T_platform
    assert (pa is None) == (pb is None)
    if pa is not None:
        np.testing.assert_array_equal(pa.matrix(), pb.matrix())


def test_one_call_statics_path_equals_the_reference(robot):
    pytest.importorskip("numba")
    from cablepose.models.measurements import predict
    from cablepose.solvers import dk
    from cablepose.solvers.termination import set_b

    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    term = set_b(robot, 3.0)
    loose = replace(term, max_position_std_m=10.0, max_rotation_std_rad=10.0)  # swivels-only rows stay "ok"
    rng = np.random.default_rng(19)
    sim = simulate(robot, paper_trajectory(samples=4000), None, seed=19)  # static equilibria
    X = sim.truth[::100]
    pred = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3])
    sig = statics_sigmas(robot)
    n = robot.n_cables
    kinds = {"conflict": 0, "kept": 0, "statics_only": 0, "no_pose": 0}
    for i in range(len(X)):
        z0 = np.array(pred.h[i]) + rng.normal(0.0, 1.0, robot.n_channels) * robot.channel_std
        start = pose_from_xyz_rpy(X[i] + rng.normal(0.0, 0.02, 6))
        # readings of a tilted platform (the equilibrium disagrees), missing channels (the
        # statics-only test), and a far start (the solve may fail)
        tilted = X[i] + np.r_[0, 0, 0, 0.35, 0, 0]
        zt = np.array(predict(robot, rotation_from_rpy(tilted[None, 3:]), tilted[None, :3]).h[0])
        z_s = z0.copy()
        z_s[:n] = np.nan  # swivels only: 4 readings and the statics rows
        z_s[2 * n:] = np.nan
        far = pose_from_xyz_rpy(X[i] + np.r_[0.0, 0.0, 6.0, 0.0, 0.0, 0.0])  # above the pulleys
        for z, s0, tm in ((z0, start, term), (zt, pose_from_xyz_rpy(tilted), term), (z_s, start, term),
                          (z_s, start, loose), (z0, far, term)):
            used = np.isfinite(z)
            for s in (None, sig, 4.0 * sig):
                for cov in (True, False):
                    ref = _reference(robot, z, s0, tm, used, cov, s)
                    new = dk._solve_compiled_statics_gated(robot, z, s0, tm, used, cov, s)
                    _same(new, ref)
                    flags = ref.flags.split(";")
                    key = ("conflict" if "statics_conflict" in flags else "statics_only" if "statics_only" in flags
                           else "kept" if ref.status.has_pose else "no_pose")
                    kinds[key] += 1
    assert all(v > 0 for v in kinds.values()), kinds  # every branch was compared


def test_the_solve_returns_the_chi_square_of_its_last_evaluation(robot):
    """The statics chi-square the compiled solve returns (from its own last evaluation) is
    bitwise the one a separate evaluation at its solution gives (statics_conflict)."""
    pytest.importorskip("numba")
    from cablepose.models.measurements import predict
    from cablepose.solvers import dk
    from cablepose.solvers.termination import set_b

    term = set_b(robot, 3.0)
    rng = np.random.default_rng(7)
    X = random_workspace_poses(rng, 30)
    pred = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3])
    seen = 0
    for i in range(len(X)):
        z = np.array(pred.h[i]) + rng.normal(0.0, 1.0, robot.n_channels) * robot.channel_std
        for s in (None, 3.0 * statics_sigmas(robot)):
            res, chi2 = dk._solve_compiled_statics(robot, z, pose_from_xyz_rpy(X[i] + 0.01), term, np.isfinite(z),
                                                   True, s)
            if res.status.has_pose:
                seen += 1
                assert chi2 == dk.statics_conflict(robot, res.world_T_platform, s)
            else:
                assert np.isnan(chi2)
    assert seen >= 30


def test_trajectory_with_statics_rows_equals_the_reference_path(robot, monkeypatch):
    """solve_trajectory with statics rows (auto's motion noise, faults, plausibility) gives the
    same table with the one-call path as with the reference path."""
    pytest.importorskip("numba")
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory
    from cablepose.solvers import dk
    from cablepose.solvers.faults import FaultSettings
    from cablepose.solvers.plausibility import PlausibilityCheck
    from cablepose.solvers.termination import set_b

    sim = simulate(robot, paper_trajectory(samples=400), load_errors(robot, "table3_gaussian"), seed=3)
    Z = np.array(sim.measurements, dtype=float)
    Z[50:60, 2] = np.nan  # a gap
    Z[120, 5] += 0.2  # a spike the gate drops
    term = set_b(robot, 3.0)
    kw = dict(statics=True, statics_motion=True, faults=FaultSettings(), plausibility=PlausibilityCheck(),
              t=sim.t)
    new = dk.solve_trajectory(robot, Z, term, **kw)
    monkeypatch.setattr(dk, "_solve_compiled_statics_gated", _reference)
    monkeypatch.setattr(dk, "FAST_ROWS", False)  # every row through solve_sample, which calls the reference
    ref = dk.solve_trajectory(robot, Z, term, **kw)
    for f in ("xyz_rpy", "iterations", "cost", "covariance", "residuals"):
        np.testing.assert_array_equal(getattr(new, f), getattr(ref, f), err_msg=f)
    assert list(new.status) == list(ref.status)
    assert list(new.flags) == list(ref.flags)
    assert list(new.message) == list(ref.message)


def test_compiled_statics_rows_equal_the_numpy_model(robot):
    """The smoother's compiled statics rows (kernels.statics_residual_rows) are the numpy
    statics_residual to rounding: declared and per-row sigmas, the penalty off, an invalid pose."""
    pytest.importorskip("numba")
    from cablepose.models.statics import statics_residual
    from cablepose.solvers.kernels import statics_residual_rows

    rng = np.random.default_rng(21)
    X = random_workspace_poses(rng, 60)
    X[5] = np.nan  # no pose: the cable model is invalid there
    R, p = rotation_from_rpy(X[:, 3:]), X[:, :3]
    sig = statics_sigmas(robot) * rng.uniform(1.0, 5.0, (len(X), 1))
    for kw in ({}, {"sigmas": sig}, {"sigmas": sig, "tension_floor_n": -np.inf}, {"tension_floor_n": 2.0}):
        ref = statics_residual(robot, R, p, **kw)
        new = statics_residual_rows(robot, R, p, **kw)
        np.testing.assert_array_equal(new.valid, ref.valid)
        assert not new.valid[5] and new.valid.sum() >= 50
        v = ref.valid
        for f in ("residual", "jacobian", "tensions_n"):  # to rounding of the largest entry
            a, b = getattr(new, f)[v], getattr(ref, f)[v]
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-11 * np.abs(b).max(), err_msg=f)
        assert np.isnan(new.residual[~v]).all() and np.isnan(new.jacobian[~v]).all()
        assert statics_residual_rows(robot, R, p, jacobians=False, **kw).jacobian is None
