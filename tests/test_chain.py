"""The compiled chain solver of the smoothers against GTSAM (factors, linearization, solve, marginals)."""

import gtsam
import numpy as np
import pytest

from cablepose.models.rotations import rotation_from_rpy
from cablepose.sim.errors import load_errors
from cablepose.sim import faults
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.smoothing import chain_kernels as ck
from cablepose.smoothing import smoother as sm
from cablepose.smoothing.chain import ChainValues
from cablepose.smoothing.graph import linearize_measurements
from cablepose.solvers.robust import as_loss
from cablepose.smoothing.motion import MotionPrior, initial_twists, pose_key, twist_key
from cablepose.solvers.dk import measurement_matrix_mask

pytestmark = pytest.mark.skipif(not ck.available(), reason="numba is a base dependency; chain kernels need it")


def _tangent(rng, angle):
    xi = rng.standard_normal(6)
    xi[:3] *= angle / np.linalg.norm(xi[:3])
    return xi


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-4, 5e-3, 0.0101, 0.3, 1.5, 3.0, np.pi - 5e-4])
def test_se3_maps_equal_gtsam(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    xi = _tangent(rng, angle) if angle else np.r_[0, 0, 0, rng.standard_normal(3)]
    T = gtsam.Pose3.Expmap(xi)
    R, p = ck.se3_exp(xi)
    assert np.allclose(R, T.rotation().matrix(), atol=1e-14) and np.allclose(p, T.translation(), atol=1e-14)
    H = np.zeros((6, 6), order="F")
    log = gtsam.Pose3.Logmap(T, H)
    assert np.allclose(ck.se3_log(T.rotation().matrix(), T.translation()), log, atol=1e-12)
    assert np.allclose(ck.se3_jrinv(log), H, atol=1e-11)


def _problem(robot, model, n=40, loss="huber"):
    """A short swing-like log, perturbed starting states and both problems (chain and GTSAM)."""
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[3000:3000 + n], full.controlled[3000:3000 + n], full.description)
    sim = simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=3)
    t = sim.t
    Z = measurement_matrix_mask(robot, sim.measurements, "sli")
    if n > 20:
        Z[5, :] = np.nan  # a gap
        Z[7, 2] = np.nan  # a missing channel
        Z[9, :-3] = np.nan  # only the attitude: a weak (prior-only) sample
    rng = np.random.default_rng(7)
    X0 = sim.truth[:, :6] + rng.normal(0, [0.01] * 3 + [0.02] * 3, (n, 6))
    prior = MotionPrior(model=model, psd_rot=2.0, psd_trans=0.3, rw_rot=0.05, rw_trans=0.05)
    q_int = np.tile(prior.q, (n - 1, 1)) * np.linspace(0.5, 2, n - 1)[:, None] if model == "wnoa" else None
    L = as_loss(loss)
    weak = [9, 20] if n > 20 else []
    gp = sm._make_problem(False, robot, t, Z, prior, q_int, X0, L, "gtsam", weak)
    cp = sm._make_problem(True, robot, t, Z, prior, q_int, X0, L, "vectorized", weak)
    M0 = np.zeros((n, 4, 4))
    M0[:, :3, :3] = rotation_from_rpy(X0[:, 3:])
    M0[:, :3, 3] = X0[:, :3]
    M0[:, 3, 3] = 1
    V0 = initial_twists(M0, t) + rng.normal(0, 0.3, (n, 6)) if model == "wnoa" else None
    vals = gtsam.Values()
    for k in range(n):
        vals.insert(pose_key(k), gtsam.Pose3(M0[k]))
        if V0 is not None:
            vals.insert(twist_key(k), V0[k])
    return gp, cp, vals, ChainValues.from_matrices(M0, V0)


@pytest.mark.parametrize("model", ["wnoa", "random_walk"])
@pytest.mark.parametrize("loss", ["none", "huber", "cauchy"])
def test_chain_system_equals_gtsam_linearization(robot, model, loss):
    gp, cp, vals, cv = _problem(robot, model, loss=loss)
    assert cp.cost(cv) == pytest.approx(gp.cost(vals), rel=1e-12)
    gfg = gp.linearize(vals)
    H, eta = gfg.hessian(gp.ordering)
    system = cp.linearize(cv)
    Hc, gc = system.dense()
    assert system.cost == pytest.approx(gp.cost(vals), rel=1e-12)
    assert np.abs(Hc - H).max() <= 1e-11 * np.abs(H).max()
    assert np.abs(gc - eta).max() <= 1e-11 * np.abs(eta).max()
    # one Gauss-Newton step and the marginals
    bn = gfg.eliminateSequential(gp.ordering)
    d = bn.optimize()
    dg = np.concatenate([d.at(int(k)) for k in gp.state_keys.ravel()])
    dc, factor = cp.solve(system)
    assert np.abs(dc.ravel() - dg).max() <= 1e-9 * max(np.abs(dg).max(), 1.0)
    Sg, Sc = gp.marginals(vals, bn), cp.marginals(cv, factor)
    assert np.abs(Sc - Sg).max() <= 1e-9 * np.abs(Sg).max()
    # the retraction is GTSAM's
    vg, vc = vals.retract(d.scale(0.5)), cv.retract(dc, 0.5)
    assert np.abs(sm.pose_matrices(vg) - vc.matrices()).max() < 1e-12
    if model == "wnoa":
        assert np.allclose(gp.twists(vg), vc.W, atol=1e-12)
    assert cp.cost(vc) == pytest.approx(gp.cost(vg), rel=1e-11)


def test_wnoa_jacobian_is_the_derivative_at_small_steps(robot):
    """GTSAM's WNOA Jacobian approximates d(J_r^-1(xi) w)/dxi to second order in xi: at a 100 Hz
    step it matches central differences through the retraction to that order."""
    _, cp, _, cv = _problem(robot, "wnoa", n=6, loss="none")
    cp.set_measurements(np.full_like(cp.Zg, np.nan))
    cp.prior_rows = cp.prior_rows[:0]
    N, s = cv.R.shape[0], 12

    def residual_cost_grad(v):
        sys_ = cp.linearize(v)
        return sys_.g.ravel()

    g0 = residual_cost_grad(cv)
    # the cost's gradient is -g; compare with the numerical gradient of the cost
    eps = 1e-6
    num = np.zeros(N * s)
    for j in range(N * s):
        d = np.zeros((N, s))
        d.flat[j] = eps
        num[j] = (cp.cost(cv.retract(d)) - cp.cost(cv.retract(-d))) / (2 * eps)
    err = np.abs(-g0 - num).max() / np.abs(num).max()
    assert err < 1e-6  # measured 2e-9: the neglected terms are O(|xi|^3) at 10 ms steps


def test_indeterminate_system_is_reported_with_its_sample(robot):
    gp, cp, vals, cv = _problem(robot, "random_walk", loss="none")
    cp.prior_rows = cp.prior_rows[:0]  # no gauge prior: sample 5 (no data) ... still tied by the walk
    Z = cp.Zg.copy()
    Z[:, :] = np.nan
    Z[:, -3:] = cp.Zg[:, -3:]  # attitude only everywhere: positions are undetermined
    cp.set_measurements(Z)
    with pytest.raises(RuntimeError, match="Indeterminate linear system: at sample 39"):
        cp.solve(cp.linearize(cv))


def test_measurement_kernel_equals_the_vectorized_model(robot):
    gp, cp, vals, cv = _problem(robot, "wnoa", loss="cauchy")
    M = cv.matrices()
    Z = cp.Zg.copy()
    Z[11, 0] = 50.0  # a huge length: still a valid model, a large residual
    cp.set_measurements(Z)
    ref = linearize_measurements(robot, M[cp.rows], Z[cp.rows], loss=cp.loss, rows=cp.rows)
    got = cp.linearize_meas(cv)
    cols = ref.channels
    assert np.array_equal(got.rows, ref.rows)
    assert np.array_equal(got.used[:, cols], ref.used)
    assert np.allclose(np.nan_to_num(got.u[:, cols]), np.nan_to_num(ref.u), atol=1e-9, rtol=1e-12)
    assert np.allclose(got.weight[:, cols], ref.weight, rtol=1e-12)
    assert np.allclose(got.cost, ref.cost, rtol=1e-11)
    assert np.array_equal(got.valid, ref.valid)


def test_smoother_chain_and_gtsam_paths_agree(robot):
    full = paper_trajectory(rate_hz=100.0)
    n = 400
    tr = Trajectory(full.t[:n], full.controlled[:n], full.description)
    sim = simulate(robot, tr, load_errors(robot, "realistic"), seed=5)
    Z = faults.spikes(robot, sim.t, sim.measurements, "l1", fraction=0.02, magnitude_m=0.1, seed=2).measurements
    Z = faults.stuck(robot, sim.t, Z, "sigma2", 150, 60).measurements
    out = {}
    for impl in ("vectorized", "gtsam"):
        out[impl] = sm.smooth_trajectory(robot, sim.t, Z, sensors="sli", marginals=True, implementation=impl)
    a, b = out["vectorized"], out["gtsam"]
    assert list(a.status) == list(b.status)
    assert list(a.flags) == list(b.flags)
    ok = np.isfinite(b.xyz_rpy).all(axis=1)
    assert np.array_equal(ok, np.isfinite(a.xyz_rpy).all(axis=1))
    assert np.abs(a.xyz_rpy[ok] - b.xyz_rpy[ok]).max() < 1e-5
    sa, sb = np.sqrt(np.diagonal(a.covariance[ok], axis1=1, axis2=2)), np.sqrt(np.diagonal(b.covariance[ok], axis1=1, axis2=2))
    assert np.abs(sa / sb - 1).max() < 1e-3


def test_gtsam_wnoa_noise_model_turns_diagonal_at_small_q_and_the_chain_does_not():
    """GTSAM's WnoaMotionFactorPose3 builds its noise model with Gaussian::Covariance, whose
    'smart' check calls the covariance diagonal when the pose-twist terms q dt^2/2 fall below
    1e-9, dropping them (quasi-static logs: q ~ 1e-7, dt 0.05 s). The chain kernel keeps the
    exact Q(dt)^-1."""
    from cablepose.smoothing.motion import wnoa_covariance

    dt, q = 0.049, np.full(6, 1e-7)
    f = gtsam.WnoaMotionFactorPose3(gtsam.StateData(0, 1, 0.0), gtsam.StateData(2, 3, dt), q)
    assert f.noiseModel().covariance()[0, 6] == 0.0  # the trap (if GTSAM fixes it, drop the workaround note)
    rng = np.random.default_rng(1)
    T0 = gtsam.Pose3.Expmap(rng.normal(size=6) * 0.3)
    T1 = T0.compose(gtsam.Pose3.Expmap(rng.normal(size=6) * 1e-3))
    w0, w1 = rng.normal(size=6) * 0.01, rng.normal(size=6) * 0.01
    v = gtsam.Values()
    v.insert(0, T0), v.insert(1, w0), v.insert(2, T1), v.insert(3, w1)
    e = f.unwhitenedError(v)
    exact = 0.5 * e @ np.linalg.solve(wnoa_covariance(dt, q), e)
    M = np.stack([T0.matrix(), T1.matrix()])
    z3, z2 = np.zeros((1, 1, 1)), np.zeros((1, 1))
    got = ck.wnoa_assemble(np.ascontiguousarray(M[:, :3, :3]), np.ascontiguousarray(M[:, :3, 3]), np.stack([w0, w1]),
                           np.array([dt]), 1.0 / q[None, :], z3, z3, z2, False)
    assert got == pytest.approx(exact, rel=1e-9)
    assert abs(f.error(v) - exact) > 0.01 * exact  # GTSAM's differs


def test_robust_motion_loss_is_gaussian_up_to_the_mean_error_and_downweights_beyond(robot):
    _, cp, _, cv = _problem(robot, "wnoa", n=30, loss="none")
    N = cv.R.shape[0]

    def run(nu, qscale=1.0):
        D, U, g = np.zeros((N, 12, 12)), np.zeros((N - 1, 12, 12)), np.zeros((N, 12))
        d2 = np.empty(N - 1)
        c = ck.wnoa_assemble_robust(cv.R, cv.p, cv.W, cp.dt, cp.qinv * qscale, nu, D, U, g, True, d2)
        return c, D, U, g, d2

    d2_1 = run(0.0)[4]
    scale = 12.0 / np.median(d2_1)  # d2 is proportional to 1/q: half the factors below 12
    c0, D0, U0, g0, d2 = run(0.0, scale)
    c4, D4, U4, g4, _ = run(4.0, scale)
    small = d2 <= 12.0
    big = ~small
    assert small.any() and big.any()  # the perturbed start has both kinds
    rho = np.where(small, 0.5 * d2, 6.0 + 8.0 * np.log((4.0 + d2) / 16.0))
    assert c4 == pytest.approx(rho.sum(), rel=1e-12)
    assert c0 == pytest.approx(0.5 * d2.sum(), rel=1e-12)
    w = np.where(small, 1.0, 16.0 / (4.0 + d2))
    # the factor between k and k+1 is the only contribution to U_k: scaled by its weight
    assert np.allclose(U4, U0 * w[:, None, None], rtol=1e-12, atol=1e-9 * np.abs(U0).max())


def test_student_motion_loss_keeps_a_jump_sharp(robot, monkeypatch):
    """The student motion loss keeps a 25 cm jump sharp where the Gaussian prior smears it. The q
    estimate's own jump test (smoothing.psd) cuts the chain at such a jump by default, which keeps
    it sharp with either loss; it is turned off here so that the loss alone is tested."""
    from cablepose.smoothing import psd

    full = paper_trajectory(rate_hz=20.24)
    n = 1200
    tr = Trajectory(full.t[:n], full.controlled[:n], full.description)
    err = load_errors(robot, "table3_gaussian")
    J = faults.jump(robot, tr, err, 1, n // 2, offset_m=(0.0, 0.0, 0.25))

    def jump_error(ml):
        s = sm.smooth_trajectory(robot, J.t, J.measurements, loss="huber", motion_loss=ml)
        e = np.linalg.norm(s.xyz_rpy[:, :3] - J.truth[:, :3], axis=1)
        return np.nanmax(e[n // 2 - 20:n // 2 + 20])

    cut = jump_error("none")  # the default: the jump test cuts the chain there
    with monkeypatch.context() as m:
        m.setattr(psd, "_jump_transitions", lambda *a, **k: np.zeros(0, dtype=int))
        out = {ml: jump_error(ml) for ml in ("none", "student")}
    assert out["student"] < 0.5 * out["none"]
    assert cut < 0.5 * out["none"]
    with pytest.raises(ValueError, match="motion_loss"):
        sm.smooth_trajectory(robot, J.t[:50], J.measurements[:50], motion_loss="cauchy")


def test_measurement_information_equals_the_vectorized_model(robot):
    from cablepose.smoothing.chain import measurement_information

    gp, cp, vals, cv = _problem(robot, "wnoa", loss="none")
    M, Z = cv.matrices(), cp.Zg
    info, valid = measurement_information(robot, M, Z)
    rows = np.flatnonzero(np.isfinite(Z).any(axis=1))
    lin = linearize_measurements(robot, M[rows], Z[rows], loss="none")
    ref = np.einsum("kci,kcj->kij", lin.A, lin.A)
    assert np.allclose(info[rows], ref, rtol=1e-11, atol=1e-9 * np.abs(ref).max())
    assert np.array_equal(valid[rows], lin.valid)
    assert not info[np.setdiff1d(np.arange(len(Z)), rows)].any()


def test_block_cholesky_solve_and_marginals_equal_dense_linear_algebra():
    """The chain's block Cholesky, solve and marginals against numpy on a random SPD
    block-tridiagonal system (12 x 12 blocks, badly scaled as the smoother's are)."""
    rng = np.random.default_rng(11)
    N, s = 9, 12
    scale = np.geomspace(1e-3, 1e4, s)
    H = np.zeros((N * s, N * s))
    for k in range(N - 1):
        A = rng.standard_normal((2 * s, 2 * s)) * np.tile(scale, 2)
        H[k * s:(k + 2) * s, k * s:(k + 2) * s] += A.T @ A
    H += np.diag(np.tile(scale**2, N)) * 1e-3
    D = np.stack([H[k * s:(k + 1) * s, k * s:(k + 1) * s] for k in range(N)])
    U = np.stack([H[k * s:(k + 1) * s, (k + 1) * s:(k + 2) * s] for k in range(N - 1)])
    g = rng.standard_normal((N, s))
    L, Mt = D.copy(), U.copy()
    k, ratio = ck.block_cholesky(L, Mt, 1e-13)
    assert k == -1 and 0 < ratio <= 1
    Ld = np.linalg.cholesky(H)
    for j in range(N):
        assert np.allclose(L[j], Ld[j * s:(j + 1) * s, j * s:(j + 1) * s], rtol=1e-10, atol=1e-12 * np.abs(Ld).max())
    x = ck.block_solve(L, Mt, g)
    xd = np.linalg.solve(H, g.ravel())
    assert np.abs(x.ravel() - xd).max() <= 1e-9 * np.abs(xd).max()
    Sig = ck.block_marginals(L, Mt)
    Hi = np.linalg.inv(H)
    for j in range(N):
        blk = Hi[j * s:(j + 1) * s, j * s:(j + 1) * s]
        assert np.allclose(Sig[j], blk, rtol=1e-8, atol=1e-10 * np.abs(np.diag(blk)).max())
    # an indeterminate block is named
    D2 = D.copy()
    D2[4] = 0.0
    U2 = U.copy()
    U2[3] = 0.0
    U2[4] = 0.0
    assert ck.block_cholesky(D2, U2, 1e-13)[0] == 4


def test_marginals_in_place_equal_the_marginals(robot):
    _, cp, _, cv = _problem(robot, "wnoa", loss="huber")
    f = cp.factorize(cp.linearize(cv))
    ref = ck.block_marginals(f.L, f.Mt)
    S = cp.marginals(cv, f)  # consumes f: the marginals are written over its L
    assert np.array_equal(S, ref) and f.L is None


def test_systematic_covariance_is_the_rows_own_least_squares_propagation(robot):
    """G diag(sys^2) G^T with G = (J^T W J)^-1 J^T W from the vectorized model (numpy), against
    the compiled kernel path; a channel with no systematic level adds nothing."""
    from cablepose.smoothing.systematic import systematic_covariance

    _, cp, _, cv = _problem(robot, "wnoa", loss="none")
    M, Z = cv.matrices(), cp.Zg
    rows = np.flatnonzero(np.isfinite(Z).sum(axis=1) >= 6)
    sys_std = np.asarray(robot.channel_std) * np.linspace(0.1, 0.5, Z.shape[1])
    sys_std[1] = 0.0
    got = systematic_covariance(robot, M, Z, sys_std, rows)
    lin = linearize_measurements(robot, M[rows], Z[rows], loss="none")
    for j, k in enumerate(rows):
        c = lin.channels
        used = np.isfinite(Z[k, c])
        J = lin.A[j][used] * np.asarray(robot.channel_std)[c][used][:, None]  # unwhitened
        Wm = np.diag(1.0 / np.asarray(robot.channel_std)[c][used] ** 2)
        G = np.linalg.solve(J.T @ Wm @ J, J.T @ Wm)
        ref = G @ np.diag(sys_std[c][used] ** 2) @ G.T
        assert np.allclose(got[j], ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
