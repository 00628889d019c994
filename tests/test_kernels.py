"""Compiled DK kernels (cablepose.solvers.kernels) equal to the numpy reference."""

import numpy as np
import pytest
from conftest import numerical_jacobian, perturbed_guess, random_workspace_poses

from cablepose.models.measurements import predict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy, xyz_rpy_from_pose
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import paper_trajectory
from cablepose.solvers import kernels
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.termination import Status, paper_setting, set_a, set_b

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba is not installed (the numpy path is used)")


def _poses(robot, rng, count):
    X = random_workspace_poses(rng, count)
    X[0] = [0.1, -0.2, 0.6, 0.2, np.pi / 2, -0.3]  # pitch +90 deg: attitude invalid
    X[1] = [0.3, 0.1, 5.0, 0.0, 0.0, 0.0]  # far above the pulleys: cable model invalid
    X[2, 3:] = [0.1, 1e-7, 3.0]  # yaw near pi
    X[3] = np.r_[robot.entry_points_m[0] - robot.attachments_m[0], 0.0, 0.0, 0.0]  # rho_1 = 0: 0 / 0
    return X


def test_pose_model_equals_predict_including_invalid_poses(robot):
    X = _poses(robot, np.random.default_rng(7), 40)
    R, p = rotation_from_rpy(X[:, 3:]), X[:, :3]
    ref = predict(robot, R, p)
    assert not ref.valid[:2].all()  # the invalid cases are exercised
    for i in range(len(X)):
        h, J, valid = kernels.pose_model(robot, R[i], p[i])
        np.testing.assert_array_equal(valid, ref.valid[i])
        np.testing.assert_allclose(h, ref.h[i], rtol=0, atol=1e-12)
        ok = ref.valid[i]
        np.testing.assert_allclose(J[ok], ref.J[i][ok], rtol=1e-12, atol=1e-12)


def test_pose_model_rows_equals_predict_and_serves_the_calibration_model(robot, monkeypatch):
    """The compiled batch model (registered for cablepose.models.calibration.static_model) equals
    predict, invalid poses included, and the calibration model gives the same values with it."""
    from cablepose.models.calibration import CompiledPrediction, static_model

    X = _poses(robot, np.random.default_rng(8), 60)
    R, p = rotation_from_rpy(X[:, 3:]), X[:, :3]
    ref = predict(robot, R, p)
    got = kernels.pose_model_rows(robot, R, p)
    assert not ref.valid[:2].all()
    np.testing.assert_array_equal(got.valid, ref.valid)
    np.testing.assert_array_equal(np.isnan(got.h), np.isnan(ref.h))
    np.testing.assert_allclose(got.h, ref.h, rtol=0, atol=1e-12)
    ok = ref.valid
    np.testing.assert_allclose(got.J[ok], ref.J[ok], rtol=1e-12, atol=1e-12)
    assert kernels.pose_model_rows(robot, R, p, jacobians=False).J is None
    assert CompiledPrediction.rows is not None  # registered by importing the kernels
    c = np.zeros(3 * robot.n_cables + 5)
    c[2 * robot.n_cables:2 * robot.n_cables + 3] = [0.01, -0.02, 0.005]
    c[:robot.n_cables] = 0.003
    fast = static_model(robot, R[4:], p[4:], c)
    monkeypatch.setattr(CompiledPrediction, "rows", None)
    slow = static_model(robot, R[4:], p[4:], c)
    for a, b in zip(fast, slow):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_inverse_rows_equals_numpy_and_marks_singular_matrices():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(50, 6, 6))
    H = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(6)
    H[7] = 0.0
    H[7, :5, :5] = np.eye(5)  # singular
    got = kernels.inverse_rows(H)
    good = np.ones(50, bool)
    good[7] = False
    np.testing.assert_allclose(got[good], np.linalg.inv(H[good]), rtol=1e-9, atol=1e-9)
    assert np.isnan(got[7]).all()


def test_pose_model_jacobian_matches_numerical_derivative_through_retract(robot):
    X = random_workspace_poses(np.random.default_rng(8), 5)
    for x in X:
        T = pose_from_xyz_rpy(x)
        M = T.matrix()
        h, J, valid = kernels.pose_model(robot, M[:3, :3], M[:3, 3])
        assert valid.all()
        num = numerical_jacobian(lambda P: kernels.pose_model(robot, P.matrix()[:3, :3], P.matrix()[:3, 3])[0], T)
        np.testing.assert_allclose(J, num, rtol=1e-6, atol=1e-7)


def _hard_rows(robot, rng):
    """Noisy rows with every way a sample can fail, and their guesses."""
    truth = random_workspace_poses(rng, 60)
    Z = predict(robot, rotation_from_rpy(truth[:, 3:]), truth[:, :3], jacobians=False).h
    Z = Z + rng.normal(size=Z.shape) * robot.channel_std
    G = np.array([xyz_rpy_from_pose(perturbed_guess(rng, t, 0.05, 10.0)) for t in truth])
    n = robot.n_cables
    Z[0, 3] = np.inf  # nonfinite
    Z[1, :-2] = np.nan  # too few
    Z[2, n:] = np.nan  # lengths only (rank or poorly determined)
    Z[3, :n] = np.nan  # swivels and attitude
    G[4] = np.r_[robot.entry_points_m[0] - robot.attachments_m[0] + [0.0, 0.0, -0.01], 0.0, 0.0, 0.0]  # a_1 in pulley 1
    G[5] = [0.0, 0.0, 1000.0, 0.0, 0.0, 0.0]  # diverges
    Z[6, 0] += 0.5  # a gross length error
    Z[7, n + 1] = np.nan  # missing channel
    Z[8, 2 * n :] = np.nan  # no IMU
    G[9] = np.r_[robot.entry_points_m[1] - robot.attachments_m[1], 0.0, 0.0, 0.0]  # a_2 at pulley 2's entry: 0 / 0
    return Z, G


def _assert_same(a, b, max_condition):
    assert list(a.status) == list(b.status)
    np.testing.assert_array_equal(a.iterations, b.iterations)
    np.testing.assert_array_equal(a.flags, b.flags)
    np.testing.assert_allclose(a.xyz_rpy, b.xyz_rpy, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.residuals, b.residuals, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9, atol=1e-18)
    # above the limit the condition number is round-off (1e8 in one, inf in the other): only its verdict
    fine = b.condition <= max_condition
    np.testing.assert_allclose(a.condition[fine], b.condition[fine], rtol=1e-9)
    np.testing.assert_array_equal(a.condition > max_condition, b.condition > max_condition)
    np.testing.assert_array_equal(np.isnan(a.condition), np.isnan(b.condition))
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-9)
    np.testing.assert_allclose(a.grad_norm, b.grad_norm, rtol=1e-7, atol=1e-8)  # J^T r cancels at the optimum
    np.testing.assert_allclose(a.step_norm, b.step_norm, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("term_name, covariance", [("B-3sigma", True), ("set_b", True), ("set_b", False),
                                                   ("set_a_short", True)])
def test_batch_kernel_equals_numpy_on_hard_rows(robot, term_name, covariance):
    Z, G = _hard_rows(robot, np.random.default_rng(11))
    term = {"B-3sigma": paper_setting("B-3sigma", robot), "set_b": set_b(robot, 3.0),
            "set_a_short": set_a(1e-9, max_iterations=2)}[term_name]
    kw = dict(workers=1, faults=None, plausibility=None, covariance=covariance)
    a = solve_batch(robot, Z, term, G, kernel="numba", **kw)
    b = solve_batch(robot, Z, term, G, kernel="numpy", **kw)
    _assert_same(a, b, term.max_condition)
    seen = set(a.status)
    assert {Status.NONFINITE_MEASUREMENT, Status.TOO_FEW_MEASUREMENTS, Status.INVALID_GEOMETRY,
            Status.DIVERGED} <= seen
    if term_name == "set_a_short":
        assert Status.MAX_ITERATIONS in seen
    else:
        assert any(s.ok for s in seen)


def test_batch_kernel_equals_numpy_with_every_default_on_a_simulated_log(robot):
    tr = paper_trajectory(samples=1500)
    sim = simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=3)
    Z = np.array(sim.measurements, dtype=float)
    Z[100:110, 2] = 5.0  # a frozen-looking, out-of-range length
    Z[400] = np.nan
    Z[401, 0] = np.inf
    a = solve_batch(robot, Z, set_b(robot, 3.0), t=sim.t, kernel="numba")
    b = solve_batch(robot, Z, set_b(robot, 3.0), t=sim.t, kernel="numpy")
    _assert_same(a, b, 1e6)
    assert np.mean(a.ok) > 0.9


def test_kernel_name_is_checked(robot):
    with pytest.raises(ValueError, match="kernel"):
        solve_batch(robot, np.zeros((1, robot.n_channels)), set_b(robot, 3.0), np.zeros((1, 6)), kernel="cuda")


def test_per_sample_dk_with_the_compiled_model_equals_the_numpy_model(robot, monkeypatch):
    from cablepose.models.measurements import PoseModelCache
    from cablepose.solvers.dk import solve_sample, solve_trajectory

    Z, G = _hard_rows(robot, np.random.default_rng(12))
    Z, G = Z[:20], G[:20]
    term = set_b(robot, 3.0)
    fast, ref = PoseModelCache(robot, kernel="numba"), PoseModelCache(robot, kernel="numpy")
    statuses = set()
    for i in range(len(Z)):
        a = solve_sample(robot, Z[i], G[i], term, cache=fast)
        b = solve_sample(robot, Z[i], G[i], term, cache=ref)
        statuses.add(a.status)
        assert a.status is b.status and a.iterations == b.iterations
        np.testing.assert_allclose(a.xyz_rpy, b.xyz_rpy, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9, atol=1e-18)
    assert Status.INVALID_GEOMETRY in statuses and any(s.ok for s in statuses)
    a = solve_trajectory(robot, Z, term, G[0])
    monkeypatch.setattr(PoseModelCache, "default_kernel", "numpy")
    b = solve_trajectory(robot, Z, term, G[0])
    _assert_same(a, b, term.max_condition)


def test_threaded_chunks_fill_every_entry_and_equal_one_thread(robot):
    """The compiled batch path allocates its outputs uninitialised and lets threads fill row
    chunks in place: every entry of every row must be written (garbage in the arrays changes
    nothing), and two threads give exactly the one-thread result, diagnostics included."""
    from cablepose.solvers import batch

    Z, G = _hard_rows(robot, np.random.default_rng(12))
    Z, G = np.tile(Z, (150, 1)), np.tile(G, (150, 1))  # 9,000 rows: two chunks of >= _MIN_CHUNK
    assert len(Z) >= 2 * batch._MIN_CHUNK
    term = set_b(robot, 3.0)
    fresh = kernels.gauss_newton_rows(robot, Z, term, G, True, diagnostics=True)
    dirty = kernels.allocate_rows(len(Z), Z.shape[1], diagnostics=True)
    for v in dirty.values():
        v[...] = 7
    kernels.gauss_newton_rows(robot, Z, term, G, True, diagnostics=True, out=dirty)
    for k in fresh:
        np.testing.assert_array_equal(dirty[k], fresh[k], err_msg=k)
    kw = dict(faults=None, plausibility=None, covariance=True, kernel="numba")
    one, two = solve_batch(robot, Z, term, G, workers=1, **kw), solve_batch(robot, Z, term, G, workers=2, **kw)
    assert list(one.status) == list(two.status) and list(one.message) == list(two.message)
    for f in ("xyz_rpy", "iterations", "cost", "grad_norm", "step_norm", "condition", "covariance", "residuals"):
        np.testing.assert_array_equal(getattr(one, f), getattr(two, f), err_msg=f)
    d1, d2 = batch.lsq_diagnostics(one), batch.lsq_diagnostics(two)
    for k in batch._DIAG_KEYS:
        np.testing.assert_array_equal(d1[k], d2[k], err_msg=k)


def test_gram_inverse_equals_numpy_and_refuses_singular_matrices():
    """The Cholesky inverse of the batch kernel's normal matrix equals numpy's inverse to
    cond * eps on SPD matrices of condition 1 to 1e12 and scales 1e-5 to 1e5; a singular,
    indefinite or non-finite matrix returns False with an all-NaN inverse (the rank check then
    calls the row rank deficient)."""
    rng = np.random.default_rng(6)
    Hi, W = np.empty((6, 6)), np.empty((6, 12))
    for logc in (0, 3, 6, 12):
        Q, _ = np.linalg.qr(rng.normal(size=(100, 6, 6)))
        lam = 10.0 ** rng.uniform(-logc, 0, size=(100, 6))
        lam[:, 0], lam[:, 1] = 1.0, 10.0 ** -logc
        H = 10.0 ** rng.uniform(-5, 5, size=(100, 1, 1)) * (Q * lam[:, None, :]) @ Q.transpose(0, 2, 1)
        H = np.ascontiguousarray(0.5 * (H + H.transpose(0, 2, 1)))
        ref = np.linalg.inv(H)
        for h, r in zip(H, ref):
            assert kernels.gram_inverse(h, Hi, W)
            np.testing.assert_array_equal(Hi, Hi.T)
            np.testing.assert_allclose(Hi, r, rtol=0, atol=1e-13 * 10.0 ** logc * np.abs(r).max())
    for h in (np.diag([1.0, 1, 1, 1, 1, -1]), np.zeros((6, 6)), np.full((6, 6), np.nan), np.diag([1.0] * 5 + [0.0])):
        assert not kernels.gram_inverse(np.ascontiguousarray(h), Hi, W)
        assert np.isnan(Hi).all()
    # a Gram matrix singular in exact arithmetic: a round-off pivot may survive, but then the
    # inverse is so large that the kernel's 1-norm bracket (cond >= ||H||_1 ||H^-1||_1 / 6) calls
    # the row rank deficient (whitened condition number limit 1e6, i.e. 1e12 for H)
    J = rng.normal(size=(11, 6))
    J[:, 5] = J[:, 4]
    H = np.ascontiguousarray(J.T @ J)
    if kernels.gram_inverse(H, Hi, W):
        assert np.abs(H).sum(axis=0).max() * np.abs(Hi).sum(axis=0).max() / 6.0 > 1e12
    else:
        assert np.isnan(Hi).all()


def test_tridiagonal_condition_equals_jacobi_and_eigvalsh():
    """The fast condition number of the batch kernel (Householder tridiagonalization, Newton on
    the extreme eigenvalues) agrees with the Jacobi one and numpy's eigvalsh on SPD matrices of
    condition 1 to 1e6 and entry scales 1e-5 to 1e5, and flags what it cannot do (NaN: the kernel
    falls back to Jacobi) instead of returning a wrong number."""
    from cablepose.solvers import kernels

    if not kernels.available():
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(5)
    E, d, e = np.empty((6, 6)), np.empty(6), np.empty(6)
    for logc in (0, 1, 3, 6):
        Q, _ = np.linalg.qr(rng.normal(size=(300, 6, 6)))
        lam = 10.0 ** rng.uniform(-logc, 0, size=(300, 6))
        lam[:, 0], lam[:, 1] = 1.0, 10.0 ** -logc
        lam[:100, 2] = lam[:100, 0]  # a repeated largest eigenvalue
        H = 10.0 ** rng.uniform(-5, 5, size=(300, 1, 1)) * (Q * lam[:, None, :]) @ Q.transpose(0, 2, 1)
        H = np.ascontiguousarray(0.5 * (H + H.transpose(0, 2, 1)))
        ev = np.linalg.eigvalsh(H)
        ref = np.sqrt(ev[:, -1] / ev[:, 0])
        fast = np.array([kernels.tridiagonal_condition(h, E, d, e) for h in H])
        jac = np.array([kernels.exact_condition(h, E) for h in H])
        np.testing.assert_allclose(fast, jac, rtol=1e-12 * 10 ** logc + 1e-13)
        np.testing.assert_allclose(fast, ref, rtol=1e-12 * 10 ** logc + 1e-13)
    assert np.isnan(kernels.tridiagonal_condition(np.zeros((6, 6)), E, d, e))
    assert kernels.tridiagonal_condition(np.eye(6), E, d, e) == pytest.approx(1.0, rel=1e-15)
    assert kernels.tridiagonal_condition(np.diag([4.0, 1, 1, 1, 1, 1]), E, d, e) == pytest.approx(2.0, rel=1e-15)


def test_compiled_pose_std_equals_the_numpy_reference():
    """leverage.pose_std_rows (behind pose_std_from_covariance for long stacks once numba is
    loaded) gives the numpy std: random poses and SPD covariances, a NaN row, and the by-hand
    case of test_dk (a 90 deg yaw turns body x into world y)."""
    if not kernels.available():
        pytest.skip("numba is not installed")
    from cablepose.solvers.uncertainty import pose_std_from_covariance

    rng = np.random.default_rng(8)
    n = 2000
    X = np.column_stack([rng.uniform(-1, 1, (n, 3)), rng.uniform(-np.pi, np.pi, n), rng.uniform(-1.4, 1.4, n),
                         rng.uniform(-np.pi, np.pi, n)])
    A = rng.normal(size=(n, 6, 6)) * np.logspace(-4, -1, 6)
    C = A @ A.transpose(0, 2, 1)
    C[7] = np.nan
    ref = pose_std_from_covariance(X, C, kernel="numpy")
    got = pose_std_from_covariance(X, C, kernel="numba")
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    assert np.isnan(ref[7]).all() and np.isfinite(ref).sum() > 6 * (n - 2)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=0)
    np.testing.assert_allclose(pose_std_from_covariance(X, C), ref, rtol=1e-12, atol=0)  # the default
    cov = np.zeros((1, 6, 6))
    cov[0, 3, 3], cov[0, 0, 0] = 0.002**2, 0.01**2
    std = pose_std_from_covariance(np.array([[0, 0, 0.5, 0, 0, np.pi / 2]]), cov, kernel="numba")
    np.testing.assert_allclose(std[0], [0, 0.002, 0, 0.01, 0, 0], atol=1e-15)
