"""Batch DK: the per-sample estimator vectorized; equal to the GTSAM path."""

import numpy as np
import pytest
from conftest import perturbed_guess, random_workspace_poses

from cablepose.solvers.batch import guess_from_imu_and_lengths, initial_guesses, solve_batch
from cablepose.solvers.dk import solve_sample
from cablepose.models.lie import retract
from cablepose.models.measurements import predict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy, xyz_rpy_from_pose
from cablepose.solvers.termination import Status, paper_setting, set_a


def _problem(robot, count, seed, noise=True):
    rng = np.random.default_rng(seed)
    truth = random_workspace_poses(rng, count)
    Z = predict(robot, rotation_from_rpy(truth[:, 3:]), truth[:, :3], jacobians=False).h
    if noise:
        Z = Z + rng.normal(size=Z.shape) * robot.channel_std
    guesses = np.array([xyz_rpy_from_pose(perturbed_guess(rng, t, 0.05, 10.0)) for t in truth])
    return truth, Z, guesses


def test_retract_matches_gtsam(robot):
    rng = np.random.default_rng(1)
    X = random_workspace_poses(rng, 50)
    xi = rng.normal(0, 0.3, (50, 6))
    xi[:5, :3] *= 1e-6  # the small-angle branch
    R, p = retract(rotation_from_rpy(X[:, 3:]), X[:, :3], xi)
    for i in range(50):
        T = pose_from_xyz_rpy(X[i]).retract(xi[i])
        np.testing.assert_allclose(R[i], T.rotation().matrix(), atol=1e-12)
        np.testing.assert_allclose(p[i], T.translation(), atol=1e-12)


@pytest.mark.parametrize("sensors", ["sli", "li"])
def test_batch_equals_per_sample_path_with_tight_tolerances(robot, sensors):
    truth, Z, G = _problem(robot, 60, 2)
    term = set_a(1e-13, step_tol=1e-12, grad_tol=0.0)
    b = solve_batch(robot, Z, term, G, sensors=sensors, workers=1)
    for i in range(len(Z)):
        s = solve_sample(robot, Z[i], G[i], term, sensors=sensors)
        assert b.status[i] is s.status and b.iterations[i] == s.iterations
        np.testing.assert_allclose(b.xyz_rpy[i], s.xyz_rpy, atol=1e-6)
        np.testing.assert_allclose(b.covariance[i], s.covariance, rtol=1e-6, atol=1e-14)
        assert b.condition[i] == pytest.approx(s.condition, rel=1e-6)
        assert b.cost[i] == pytest.approx(s.cost, rel=1e-6, abs=1e-12)


def test_batch_with_set_b_stops_within_thresholds_like_the_gtsam_path(robot):
    truth, Z, G = _problem(robot, 80, 3)
    term = paper_setting("B-3sigma", robot)
    b = solve_batch(robot, Z, term, G, workers=1)
    agree = 0
    for i in range(len(Z)):
        s = solve_sample(robot, Z[i], G[i], term)
        assert b.status[i] is s.status
        if b.status[i] is Status.RESIDUALS:
            assert np.all(np.abs(b.residuals[i]) <= term.residual_tol)
        agree += b.iterations[i] == s.iterations and np.allclose(b.xyz_rpy[i], s.xyz_rpy, atol=1e-9)
    assert agree == len(Z)


def test_batch_degenerate_rows_match_the_gtsam_path(robot):
    truth, Z, G = _problem(robot, 8, 4)
    Z = Z.copy()
    Z[0, 2] = np.inf
    Z[1, :7] = np.nan
    G[2, :3] = robot.entry_points_m[0] - robot.attachments_m[0]
    G[2, 3:] = 0.0
    term = paper_setting("B-3sigma", robot)
    b = solve_batch(robot, Z, term, G, workers=1)
    assert b.status[0] is Status.NONFINITE_MEASUREMENT and "l3 is infinite" in b.message[0]
    assert b.status[1] is Status.TOO_FEW_MEASUREMENTS
    assert b.status[2] is Status.INVALID_GEOMETRY
    si = solve_batch(robot, Z[3:], term, G[3:], sensors="si", workers=1)
    assert all(s is Status.RANK_DEFICIENT for s in si.status)
    lim = solve_batch(robot, Z[3:], term.with_options(max_iterations=0), G[3:], workers=1)
    div = solve_batch(robot, Z[3:], term.with_options(max_position_m=0.05), G[3:], workers=1)
    for i in range(3, 8):
        for batch, t, kw in ((si, term, {"sensors": "si"}), (lim, term.with_options(max_iterations=0), {}),
                             (div, term.with_options(max_position_m=0.05), {})):
            s = solve_sample(robot, Z[i], G[i], t, **kw)
            assert batch.status[i - 3] is s.status, (batch.status[i - 3], s.status)
            assert np.isnan(batch.xyz_rpy[i - 3]).all() == (not s.ok)
    assert np.isnan(b.xyz_rpy[:3]).all()


def test_threads_give_identical_results_and_rows_out_equal_rows_in(robot, monkeypatch):
    import cablepose.solvers.batch as batch

    monkeypatch.setattr(batch, "_BLOCK", 700)  # several blocks over the threads
    truth, Z, G = _problem(robot, 5000, 5)
    Z0, G0 = Z.copy(), G.copy()
    term = paper_setting("B-sigma", robot)
    one = solve_batch(robot, Z, term, G, workers=1)
    two = solve_batch(robot, Z, term, G, workers=2)
    np.testing.assert_array_equal(Z, Z0)
    np.testing.assert_array_equal(G, G0)
    assert one.xyz_rpy.shape == (5000, 6) and two.status.shape == (5000,)
    np.testing.assert_array_equal(one.xyz_rpy, two.xyz_rpy)
    assert list(one.status) == list(two.status)


def test_initial_guesses_without_sequential_dependency(robot):
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    sim = simulate(robot, paper_trajectory(rate_hz=1.0), load_errors(robot, "table3_gaussian"), seed=1)
    term = paper_setting("B-3sigma", robot)
    dec = initial_guesses(robot, sim.measurements, term, method="decimated", stride=20)
    err = np.linalg.norm(dec[:, :3] - sim.truth[:, :3], axis=1)
    assert np.median(err) < 0.01 and err.max() < 0.15
    imu, ok = guess_from_imu_and_lengths(robot, sim.measurements)
    assert ok.all()
    err = np.linalg.norm(imu[:, :3] - sim.truth[:, :3], axis=1)
    assert err.mean() < 0.02 and err.max() < 0.05
    b = solve_batch(robot, sim.measurements, term, guess_method="imu")
    assert b.ok.mean() > 0.99
    with pytest.raises(ValueError, match="initial guess method"):
        initial_guesses(robot, sim.measurements, term, method="magic")


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_batch_equals_gtsam_robust_path(robot, loss):
    """IRLS in numpy and GTSAM's noiseModel.Robust on per-channel factors: same iterates."""
    from cablepose.solvers.dk import solve_sample
    from cablepose.solvers.termination import set_a

    rng = np.random.default_rng(12)
    poses = random_workspace_poses(rng, 12)
    Z = predict(robot, rotation_from_rpy(poses[:, 3:]), poses[:, :3]).h + rng.normal(size=(12, 11)) * robot.channel_std
    Z[::3, 1] += 0.05  # outliers
    Z[1::3, 6] += 0.3
    G = np.array([xyz_rpy_from_pose(perturbed_guess(rng, p, 0.03, 5.0)) for p in poses])
    term = set_a(1e-12, step_tol=1e-10, grad_tol=1e-9)
    b = solve_batch(robot, Z, term, G, loss=loss, faults=None, plausibility=None)
    for i in range(12):
        a = solve_sample(robot, Z[i], G[i], term, loss=loss)
        assert a.status is b.status[i] and a.iterations == b.iterations[i]
        np.testing.assert_allclose(a.xyz_rpy, b.xyz_rpy[i], atol=1e-10)
        np.testing.assert_allclose(a.covariance, b.covariance[i], rtol=1e-6, atol=1e-14)
        assert a.cost == pytest.approx(b.cost[i], rel=1e-8)
    # the robust fits resist the outliers that move least squares
    ls = solve_batch(robot, Z, term, G, loss="none", faults=None, plausibility=None)
    err = lambda tr: np.linalg.norm(tr.xyz_rpy[::3, :3] - poses[::3, :3], axis=1).mean()  # noqa: E731
    assert err(b) < err(ls)


def _faulty_log(robot, samples=1200):
    """Realistic errors with spikes on l1 and sigma2, a dead l2 and a slip of l3 (100 Hz)."""
    from dataclasses import replace

    from cablepose.sim import faults as inject
    from cablepose.sim.errors import load_errors, shipped_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    traj = paper_trajectory(rate_hz=100.0)
    traj = replace(traj, t=traj.t[:samples], controlled=traj.controlled[:samples])
    sim = simulate(robot, traj, load_errors(robot, shipped_errors("realistic")), seed=5)
    t, Z = sim.t, sim.measurements
    Z = inject.spikes(robot, t, Z, "l1", fraction=0.03, magnitude_m=0.10, seed=1).measurements
    Z = inject.spikes(robot, t, Z, "sigma2", fraction=0.03, magnitude_deg=30.0, seed=2).measurements
    Z = inject.dead(robot, t, Z, "l2", 300, 80).measurements
    Z = inject.slip(robot, t, Z, "l3", 700, offset_m=0.02).measurements
    return t, Z


def _gate_rows_reference(robot, Z, termination, covariance, loss, out, gate, kernel=None, std=None, margin=9.0):
    """The gate as first written: every row examined in every round, one re-solve per row and
    candidate, full copies (the reference); the removal kept is faults.gate_decide's."""
    from dataclasses import fields, replace

    from cablepose.solvers import batch
    from cablepose.solvers.dk import DKTrajectory, add_flag
    from cablepose.solvers.faults import INCONSISTENT, gate_candidates, gate_decide, gate_order, whitened_cost
    from cablepose.solvers.termination import Status

    def assign(out, q, new, k):
        cols = {f.name: np.array(getattr(out, f.name), copy=True) for f in fields(DKTrajectory)}
        for name in cols:
            cols[name][q] = getattr(new, name)[k]
        return DKTrajectory(**cols)

    names = robot.channel_names
    std = robot.channel_std if std is None else std
    Z = np.array(Z, dtype=float)
    dropped = [[] for _ in range(Z.shape[0])]
    live = np.array([s.has_pose for s in out.status], dtype=bool)
    for _ in range(Z.shape[1]):
        j = gate_order(out.residuals, std, gate)
        j[~live] = -1
        rows = np.flatnonzero(j >= 0)
        if not rows.size:
            break
        for q in rows:
            C = gate_candidates(robot, Z[q : q + 1], out.xyz_rpy[q : q + 1])
            tried, costs = [], np.full(C.shape, np.inf)
            for k, c in enumerate(C[0]):
                if c < 0:
                    tried.append(None)
                    continue
                zq = Z[q : q + 1].copy()
                zq[0, c] = np.nan
                new = batch._solve_rows(robot, zq, termination, out.xyz_rpy[q : q + 1], covariance, loss, kernel)
                tried.append((zq, new))
                if new.status[0].has_pose:
                    costs[0, k] = whitened_cost(new.residuals, robot.channel_std)[0]
            poses = np.array([[t[1].xyz_rpy[0] if t is not None else np.full(6, np.nan) for t in tried]])
            choice, pick, best = gate_decide(C, costs, np.array([np.isfinite(Z[q]).sum()]), margin, poses,
                                             whitened_cost(out.residuals[q : q + 1], robot.channel_std))
            if choice[0] == -1:
                live[q] = False
                continue
            if choice[0] == INCONSISTENT:
                e = np.abs(out.residuals[q] / std)
                w = int(np.nanargmax(e))
                status, flags, message = (np.array(out.status, copy=True), np.array(out.flags, copy=True),
                                          np.array(out.message, copy=True))
                status[q] = Status.POORLY_DETERMINED
                flags[q] = add_flag(flags[q], "inconsistent")
                if best[0] >= 0:
                    flags[q] = add_flag(flags[q], f"suspect:{names[best[0]]}")
                note = (f"readings inconsistent: {names[w]} beyond the fault gate (whitened residual {e[w]:.3g} > "
                        f"{gate:g}) and no single channel explains it ({int(np.isfinite(e).sum())} residuals)")
                message[q] = f"{message[q]}; {note}" if message[q] else note
                out = replace(out, status=status, flags=flags, message=message)
                live[q] = False
                continue
            zq, new = tried[pick[0]]
            dropped[q].append(names[choice[0]])
            out = assign(out, q, new, 0)
            Z[q] = zq[0]
    flags, message = np.array(out.flags, copy=True), np.array(out.message, copy=True)
    for q in np.flatnonzero([bool(d) for d in dropped]):
        for nm in dropped[q]:
            flags[q] = add_flag(flags[q], f"dropped:{nm}")
        msg = f"dropped {', '.join(dropped[q])} (whitened residual > {gate:g})"
        message[q] = f"{message[q]}; {msg}" if message[q] else msg
    return replace(out, flags=flags, message=message)


def _assert_same_trajectory(a, b):
    from dataclasses import fields

    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x.dtype == object:
            assert list(x) == list(y), f.name
        else:
            np.testing.assert_array_equal(x, y, err_msg=f.name)


def test_incremental_gate_equals_the_all_rows_reference_on_faulty_data(robot, monkeypatch):
    from cablepose.solvers import batch

    t, Z = _faulty_log(robot)
    term = paper_setting("B-3sigma", robot)
    fast = solve_batch(robot, Z, term, t=t, workers=1)
    monkeypatch.setattr(batch, "_gate_rows", _gate_rows_reference)
    ref = solve_batch(robot, Z, term, t=t, workers=1)
    assert sum("dropped:" in f for f in ref.flags) > 20  # the gate had work to do
    assert sum("slip:l3" in f for f in ref.flags) > 100
    _assert_same_trajectory(fast, ref)


def test_merged_fault_report_equals_the_row_by_row_merge(robot):
    from dataclasses import replace

    from cablepose.solvers.batch import _merge_fault_report
    from cablepose.solvers.dk import _merge_report
    from cablepose.solvers.faults import detect_channel_faults

    t, Z = _faulty_log(robot)
    term = paper_setting("B-3sigma", robot)
    base = solve_batch(robot, Z, term, t=t, faults=None)
    report = detect_channel_faults(robot, t, Z, xyz_rpy=base.xyz_rpy)
    flags = np.array(base.flags, copy=True)
    message = np.array(base.message, copy=True)
    hit = np.flatnonzero(report.mask.any(axis=1))
    assert hit.size > 100
    flags[hit[::7]] = "reseeded"  # rows with flags / messages of their own
    flags[hit[1::7]] = report.flags[hit[1]].split(";")[0]  # ... one of them already the report's
    message[hit[::5]] = "earlier note"
    a = replace(base, flags=flags.copy(), message=message.copy())
    b = replace(base, flags=flags.copy(), message=message.copy())
    _merge_report(a, report)
    _merge_fault_report(b, report)
    assert list(a.flags) == list(b.flags) and list(a.message) == list(b.message)


def test_compiled_honest_std_equals_numpy_on_faulty_data(robot):
    pytest.importorskip("numba")
    from cablepose.solvers.honest import inflated_covariance, status_mask, variance_factors

    t, Z = _faulty_log(robot)
    d = solve_batch(robot, Z, paper_setting("B-3sigma", robot), t=t)
    has = status_mask(d.status)
    assert list(has) == [s.has_pose for s in d.status] and list(status_mask(d.status, "ok")) == list(d.ok)
    f0 = variance_factors(robot, d.xyz_rpy, d.residuals, has, kernel="numpy")
    f1 = variance_factors(robot, d.xyz_rpy, d.residuals, has, kernel="numba")
    assert f0.max() > 1.02  # realistic errors: some channel's sigma is inflated (l1: 1.047)
    np.testing.assert_allclose(f1, f0, rtol=1e-12)
    f2 = variance_factors(robot, d.xyz_rpy, d.residuals, has, iterations=3, kernel="numpy")
    np.testing.assert_allclose(variance_factors(robot, d.xyz_rpy, d.residuals, has, iterations=3, kernel="numba"),
                               f2, rtol=1e-12)
    used = np.isfinite(d.residuals)
    used[5, :6] = False  # 5 readings: singular, NaN in both
    c0 = inflated_covariance(robot, d.xyz_rpy, used, f0, kernel="numpy")
    c1 = inflated_covariance(robot, d.xyz_rpy, used, f0, kernel="numba")
    np.testing.assert_array_equal(np.isnan(c1), np.isnan(c0))
    assert np.isnan(c0[5]).all() and np.isfinite(c0).reshape(len(c0), -1).all(axis=1).sum() > 1000
    scale = np.abs(np.nan_to_num(c0)).max(axis=(1, 2), keepdims=True) + 1e-300
    np.testing.assert_allclose(c1 / scale, c0 / scale, rtol=0, atol=1e-12)


def test_kernel_diagnostics_equal_the_model_based_projection_and_factors(robot, monkeypatch):
    """The compiled kernel's least-squares diagnostics at its solutions (no second model
    evaluation) equal what the slip detector and honest_std compute from the model at the final
    poses, the default path gives the same trajectory with or without them, and they are dropped
    as soon as the poses are changed."""
    pytest.importorskip("numba")
    from dataclasses import replace

    from cablepose.solvers import batch
    from cablepose.solvers.faults import _residual_projection
    from cablepose.solvers.honest import honest_std, inflated_covariance, status_mask, variance_factors

    t, Z = _faulty_log(robot)
    term = paper_setting("B-3sigma", robot)
    d = solve_batch(robot, Z, term, t=t, workers=1)
    diag = batch.lsq_diagnostics(d)
    assert diag is not None
    # at the final poses, on the readings each row was solved with (a NaN residual: not used)
    Zu = np.where(np.isfinite(d.residuals), Z, np.nan)
    rw, q = _residual_projection(robot, Zu, d.xyz_rpy, kernel="numpy")
    rw1, q1 = batch._projection_from_diagnostics(robot, Zu, d)
    assert np.isfinite(rw).sum() > 10000
    np.testing.assert_array_equal(np.isnan(rw1), np.isnan(rw))
    np.testing.assert_allclose(rw1, rw, rtol=0, atol=1e-9)
    np.testing.assert_allclose(q1, q, rtol=0, atol=1e-12)
    has = status_mask(d.status)
    f0 = variance_factors(robot, d.xyz_rpy, d.residuals, has, kernel="numpy")
    assert f0.max() > 1.02  # realistic errors: the inflated covariance is recomputed below (l1: 1.047)
    np.testing.assert_allclose(variance_factors(robot, d.xyz_rpy, d.residuals, has, diagnostics=diag), f0, rtol=1e-12)
    used = np.isfinite(d.residuals)
    c0 = inflated_covariance(robot, d.xyz_rpy, used, f0, kernel="numpy")
    c1 = inflated_covariance(robot, d.xyz_rpy, used, f0, jacobian=diag["jacobian"])  # no model evaluation
    np.testing.assert_array_equal(np.isnan(c1), np.isnan(c0))
    scale = np.abs(np.nan_to_num(c0)).max(axis=(1, 2), keepdims=True) + 1e-300
    np.testing.assert_allclose(np.nan_to_num(c1) / scale, np.nan_to_num(c0) / scale, rtol=0, atol=1e-11)
    # the default path without the kernel's projection (the model evaluated again) is the same
    monkeypatch.setattr(batch, "_projection_from_diagnostics", lambda *a: None)
    ref = solve_batch(robot, Z, term, t=t, workers=1)
    _assert_same_trajectory(d, ref)
    # honest_std from the diagnostics equals honest_std without them (replace drops them)
    plain = replace(d)
    assert batch.lsq_diagnostics(plain) is None
    (h1, g1), (h0, g0) = honest_std(robot, d, term), honest_std(robot, plain, term)
    np.testing.assert_allclose(g1, g0, rtol=1e-12)
    assert list(h1.status) == list(h0.status) and list(h1.message) == list(h0.message)
    assert list(h1.flags) == list(h0.flags)
    np.testing.assert_array_equal(np.isnan(h1.covariance), np.isnan(h0.covariance))
    np.testing.assert_allclose(np.nan_to_num(h1.covariance), np.nan_to_num(h0.covariance), rtol=1e-10, atol=1e-18)
    # a pose changed after the solve: the diagnostics no longer belong to it
    d.xyz_rpy[np.flatnonzero(has)[0], 0] += 1e-3
    assert batch.lsq_diagnostics(d) is None
