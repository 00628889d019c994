"""The dynamics factor's centre of mass as one estimated variable (issue 21): the Newton-Euler
rows' derivative w.r.t. the offset dr_G (numpy model and compiled twin, against numerical
derivatives and each other), the chain's Schur-complement solve of its columns, and the
smoother's estimate of a wrong robot file's centre of mass."""

import dataclasses

import numpy as np
import pytest

from cablepose.models.dynamics import dynamics_residual, dynamics_residual_chain
from cablepose.models.rotations import rotation_from_rpy
from cablepose.smoothing.chain import ChainProblem, ChainValues, GlobalBlocks
from cablepose.smoothing.physics import DYNAMICS_CORRELATION_S, DynamicsTerms, PhysicsTerms

from conftest import random_workspace_poses

OFFSET = np.array([0.002, -0.003, 0.001])


def _intervals(rng, n):
    X0 = random_workspace_poses(rng, n)
    X1 = X0 + rng.normal(0, 0.003, X0.shape)
    W0 = rng.normal(0, 0.8, (n, 6))
    W1 = W0 + rng.normal(0, 0.05, (n, 6))
    return rotation_from_rpy(X0[:, 3:]), X0[:, :3], W0, rotation_from_rpy(X1[:, 3:]), X1[:, :3], W1


def _chain(robot, rng, N=12):
    X = random_workspace_poses(rng, 1) + np.cumsum(rng.normal(0, 0.01, (N, 6)), axis=0)
    W = rng.normal(0, 0.8, (N, 6))
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.004, 0.015, N - 1))])
    M4 = np.zeros((N, 4, 4))
    M4[:, :3, :3], M4[:, :3, 3], M4[:, 3, 3] = rotation_from_rpy(X[:, 3:]), X[:, :3], 1.0
    return ChainValues.from_matrices(M4, W).with_globals(OFFSET), t


@pytest.mark.parametrize("floor", [0.0, 40.0])
def test_com_jacobian_is_the_numerical_derivative(robot, floor):
    """d residual / d dr_G of the numpy model against central differences (noise held), with the
    tension penalty active; the offset is the same as a robot file whose centre of mass moved."""
    R0, p0, W0, R1, p1, W1 = _intervals(np.random.default_rng(3), 8)
    base = dynamics_residual(robot, R0, p0, W0, R1, p1, W1, 0.01, tension_floor_n=floor, com_offset_m=OFFSET,
                             com_jacobian=True)
    assert base.valid.all() and (base.residual[:, 6:] > 0).any()
    moved = dataclasses.replace(robot, center_of_mass_m=robot.center_of_mass_m + OFFSET)
    same = dynamics_residual(moved, R0, p0, W0, R1, p1, W1, 0.01, tension_floor_n=floor, jacobians=False)
    np.testing.assert_allclose(base.residual, same.residual, rtol=1e-12, atol=1e-12)
    held = np.concatenate([base.sigmas, base.penalty_std_n], axis=1)
    # the rows are quadratic in dr_G (a_G linear, (R r_G) x f bilinear): central differences are
    # exact at any step, and a 1 mm step keeps the least-squares elimination's round-off small
    h = 1e-3
    num = np.empty_like(base.com_jacobian)
    same = np.ones(base.residual.shape, dtype=bool)  # the penalty rows whose active set the steps keep
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        up, dn = (dynamics_residual(robot, R0, p0, W0, R1, p1, W1, 0.01, tension_floor_n=floor, sigmas=held,
                                    com_offset_m=OFFSET + s * e, jacobians=False).residual for s in (1, -1))
        num[:, :, j] = (up - dn) / (2 * h)
        same &= ((up > 0) == (base.residual > 0)) & ((dn > 0) == (base.residual > 0))
    same[:, :6] = True
    assert (same[:, 6:] & (base.residual[:, 6:] > 0)).any()
    np.testing.assert_allclose(base.com_jacobian[same], num[same], rtol=1e-5, atol=1e-6 * np.abs(num).max())
    assert np.abs(num[:, :6]).max() > 1.0  # the rows do depend on the centre of mass


def test_estimated_com_leaves_its_share_out_of_the_noise(robot):
    """com_std_m = 0: the noise is the model error, mass and inertia only (smaller, never larger)."""
    R0, p0, W0, R1, p1, W1 = _intervals(np.random.default_rng(4), 20)
    a = dynamics_residual(robot, R0, p0, W0, R1, p1, W1, 0.01, jacobians=False)
    b = dynamics_residual(robot, R0, p0, W0, R1, p1, W1, 0.01, jacobians=False, com_std_m=0.0)
    exact = dataclasses.replace(robot, center_of_mass_std_m=0.0)
    c = dynamics_residual(exact, R0, p0, W0, R1, p1, W1, 0.01, jacobians=False)
    np.testing.assert_allclose(b.sigmas, c.sigmas, rtol=1e-12)
    assert (b.sigmas <= a.sigmas).all() and (b.sigmas < 0.5 * a.sigmas).any()


def test_pinned_components_noise_is_their_exact_linear_effect(robot):
    """``com_pinned_std_m``: the w_hat columns of the offset (``_com_dwh``) are the numerical
    derivative of w_hat w.r.t. r_G, and each row's variance grows by sum_a (c_a d w_hat / d r_G,a)^2:
    a pinned z adds to the noise of the rows it moves (the moving intervals' force rows, the
    moments of a tilted platform)."""
    from cablepose.models.dynamics import _com_dwh, _pose_parts, accelerations

    R0, p0, W0, R1, p1, W1 = _intervals(np.random.default_rng(8), 20)
    dt = 0.01

    def what(rG):
        om, al, aG, tq = accelerations(robot, W0, W1, dt, rG)
        f0, RrG0, wh0 = _pose_parts(robot, R0, aG, tq, rG)
        f1, RrG1, wh1 = _pose_parts(robot, R1, aG, tq, rG)
        return 0.5 * (wh0 + wh1), (R0, R1, f0, f1, RrG0, RrG1, al, om)

    rG = robot.center_of_mass_m
    d = _com_dwh(*what(rG)[1])
    h = 1e-4
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        num = (what(rG + e)[0] - what(rG - e)[0]) / (2 * h)
        np.testing.assert_allclose(d[:, :, j], num, rtol=1e-6, atol=1e-9)
    pin = np.array([0.0, 0.0, robot.center_of_mass_std_m])
    a = dynamics_residual(robot, R0, p0, W0, R1, p1, W1, dt, jacobians=False, com_std_m=0.0)
    b = dynamics_residual(robot, R0, p0, W0, R1, p1, W1, dt, jacobians=False, com_std_m=0.0, com_pinned_std_m=pin)
    iso = dynamics_residual(robot, R0, p0, W0, R1, p1, W1, dt, jacobians=False)
    np.testing.assert_allclose(b.sigmas ** 2 - a.sigmas ** 2, (pin[2] * d[:, :, 2]) ** 2, rtol=1e-9, atol=1e-18)
    assert (b.sigmas > a.sigmas * (1 + 1e-3)).any() and (b.sigmas >= a.sigmas).all()
    # the isotropic 5 mm share is much wider in the moments (its horizontal part is a tilt)
    assert np.median(iso.sigmas[:, 3:5] / b.sigmas[:, 3:5]) > 1.5


@pytest.mark.parametrize("floor, axes", [(0.0, (0, 1, 2)), (40.0, (0, 1, 2)), (40.0, (0, 1))])
def test_compiled_com_columns_equal_the_numpy_model(robot, floor, axes):
    """The compiled twin's dr_G Jacobian and its global blocks (coupling C, H_gg, g_c, with the
    offset's prior) equal the numpy path's, first with the noise evaluated, then held; the costs
    too; and the compiled residual's numerical derivative w.r.t. dr_G is its Jacobian. With only
    x and y estimated (the smoother's default), the global blocks are those two columns and the
    noise counts the pinned z's share, the same in both."""
    values, t = _chain(robot, np.random.default_rng(5))
    N = len(t)
    G = len(axes)
    pinned = np.array([0.0 if a in axes else robot.center_of_mass_std_m for a in range(3)])
    terms = {k: DynamicsTerms(robot, t, tension_floor_n=floor, kernel=k, estimate_com=True, com_axes=axes)
             for k in ("numba", "numpy")}
    assert all(d.n_global == G for d in terms.values())
    values = values.with_globals(OFFSET[list(axes)])
    off = np.where(pinned > 0, 0.0, OFFSET)
    ref = dynamics_residual_chain(robot, values.R, values.p, values.W, np.diff(t), correlation_s=DYNAMICS_CORRELATION_S,
                                  tension_floor_n=floor, com_offset_m=off, com_jacobian=True, com_std_m=0.0,
                                  penalty_com_std_m=robot.center_of_mass_std_m, com_pinned_std_m=pinned)
    _, got = terms["numba"].compiled(values.R, values.p, values.W, True, store_jacobians=True, com=off)
    ok = ref.valid
    assert ok.all()
    if floor > 0:
        assert (ref.residual[:, 6:] > 0).any()
    np.testing.assert_allclose(got.com_jacobian, ref.com_jacobian, rtol=1e-7, atol=1e-7 * np.abs(ref.com_jacobian).max())
    np.testing.assert_allclose(got.sigmas, ref.sigmas, rtol=1e-9)
    np.testing.assert_allclose(got.penalty_std_n, ref.penalty_std_n, rtol=1e-9)
    # the tension-deficit std counts the file's centre-of-mass std: wider than the noise's own
    tight = dynamics_residual_chain(robot, values.R, values.p, values.W, np.diff(t), correlation_s=DYNAMICS_CORRELATION_S,
                                    com_offset_m=OFFSET, com_std_m=0.0, jacobians=False)
    assert (ref.penalty_std_n >= tight.penalty_std_n * (1 - 1e-9)).all()
    assert (ref.penalty_std_n > 1.5 * tight.penalty_std_n).any()
    for _ in range(2):  # first linearization: the noise evaluated; then held
        out = {}
        for k, d in terms.items():
            D, U, g = np.zeros((N, 12, 12)), np.zeros((N - 1, 12, 12)), np.zeros((N, 12))
            glob = GlobalBlocks.zeros(N, 12, G)
            c = d.add_to_chain(values, D, U, g, glob)
            out[k] = (c, d.cost(values), D, U, g, glob.C, glob.H, glob.g)
        a, b = out["numba"], out["numpy"]
        np.testing.assert_allclose(a[:2], b[:2], rtol=1e-9)
        for u, v in zip(a[2:], b[2:]):  # g = -J^T r sums large whitened rows: round-off ~1e-6 of its largest
            np.testing.assert_allclose(u, v, rtol=1e-7, atol=1e-6 * np.abs(v).max())
        assert np.abs(a[5]).max() > 0 and (np.linalg.eigvalsh(a[6]) > 0).all()
    d = terms["numba"]
    h = 1e-3  # quadratic in dr_G: exact central differences (as above)
    num = np.empty((N - 1, got.residual.shape[1], 3))
    base = d.compiled(values.R, values.p, values.W, True, store_jacobians=True, com=off)[1]
    same = np.ones(base.residual.shape, dtype=bool)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        up, dn = (d.compiled(values.R, values.p, values.W, False, com=off + s * e)[1].residual for s in (1, -1))
        num[:, :, j] = (up - dn) / (2 * h)
        same &= ((up > 0) == (base.residual > 0)) & ((dn > 0) == (base.residual > 0))
    same[:, :6] = True
    np.testing.assert_allclose(base.com_jacobian[same], num[same], rtol=1e-5, atol=1e-6 * np.abs(num).max())


def test_schur_solve_equals_the_dense_augmented_system(robot):
    """The chain's step with the 3 global columns (banded solve for [g, C], then the 3 x 3 Schur
    system) equals the dense solve of the whole augmented system, and its global covariance the
    dense inverse's block; the cost's decrease along it matches the linear model (H, g)."""
    from cablepose.smoothing.motion import MotionPrior

    values, t = _chain(robot, np.random.default_rng(6), N=10)
    N = len(t)
    Z = np.full((N, robot.channel_std.size), np.nan)
    prior = MotionPrior().with_psd(np.full(6, 1.0))
    M = values.matrices()
    prob = ChainProblem(robot, t, Z, prior, None, "none", (np.arange(N), M, 0.01), 10.0,
                        physics=PhysicsTerms([DynamicsTerms(robot, t, estimate_com=True)]))
    system = prob.linearize(values)
    assert system.glob is not None
    H, g = system.dense()
    C = system.glob.C.reshape(N * 12, 3)
    Hf = np.block([[H, C], [C.T, system.glob.H]])
    gf = np.concatenate([g, system.glob.g])
    rhs = system.rhs()
    want = np.linalg.solve(Hf, gf)
    cov = np.linalg.inv(Hf)[-3:, -3:]
    delta, _ = prob.solve(system)
    assert delta.shape == (N + 1, 12)
    np.testing.assert_allclose(delta[:N].ravel(), want[:-3], rtol=1e-7, atol=1e-10 * np.abs(want).max())
    np.testing.assert_allclose(delta[N, :3], want[-3:], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(delta[N, 3:], 0.0)
    np.testing.assert_allclose(prob.global_covariance, cov, rtol=1e-6)
    np.testing.assert_allclose(rhs[N, :3], system.glob.g)
    moved = values.retract(delta, 1e-4)
    np.testing.assert_allclose(moved.c, OFFSET + 1e-4 * delta[N, :3])
    # a small step: the cost falls by g^T delta alpha to first order
    c0, c1 = prob.cost(values), prob.cost(moved)
    assert c0 - c1 == pytest.approx(1e-4 * float(gf @ want), rel=1e-2)


def test_smoother_estimates_a_wrong_files_centre_of_mass(robot):
    """sli on 3 s of the simulated swing, the estimator's robot file off by (3, 4, 0) mm in the
    centre of mass (and +2% mass): the smoother's estimated offset is the file's error (-3, -4,
    0) mm within 3 of its std in x and y, their std well below the prior's, z (which the swing
    hardly shows) near the prior; with the right file the offset is 0 within 3 std. The pose
    errors are no worse than with the centre of mass fixed at the wrong file's."""
    from cablepose.evaluation import ape
    from cablepose.sim.dynamics import simulate_swing
    from cablepose.smoothing.smoother import smooth_trajectory

    sw = simulate_swing(robot, 3.0, 100.0)
    Z = sw.clean + np.random.default_rng(1).normal(size=sw.clean.shape) * robot.channel_std
    err = np.array([0.003, 0.004, 0.0])
    wrong = dataclasses.replace(robot, mass_kg=1.02 * robot.mass_kg, center_of_mass_m=robot.center_of_mass_m + err)
    for r, truth in ((wrong, -err), (robot, np.zeros(3))):
        res = smooth_trajectory(r, sw.t, Z, sensors="sli", dynamics=True)
        assert "not converged" not in res.stop_reason and "centre-of-mass offset estimated" in res.stop_reason
        c, s = np.array(res.physics["com_offset_m"]), np.array(res.physics["com_offset_std_m"])
        assert (np.abs(c - truth)[:2] <= 3 * s[:2]).all(), (c, s)
        assert (s[:2] < 0.1 * robot.center_of_mass_std_m).all() and s[2] > 0.5 * robot.center_of_mass_std_m
        assert res.physics["com_offset_role"] == "within_prior" and "beyond its prior" not in res.stop_reason
    # the same 5 mm error in a file that claims its centre of mass to 0.5 mm: the offset leaves
    # its prior, and the result says it takes up model error instead of reporting a measurement
    tight = dataclasses.replace(wrong, center_of_mass_std_m=0.0005)
    res = smooth_trajectory(tight, sw.t, Z, sensors="sli", dynamics=True)
    assert res.physics["com_offset_prior_chi2"] > 11.345, res.physics
    assert res.physics["com_offset_role"] == "absorbs_model_error" and "beyond its prior" in res.stop_reason
    fixed = smooth_trajectory(wrong, sw.t, Z, sensors="sli", dynamics=True, dynamics_com=False)
    assert fixed.physics == {} and "centre-of-mass" not in fixed.stop_reason
    est = smooth_trajectory(wrong, sw.t, Z, sensors="sli", dynamics=True)
    assert ape(est.xyz_rpy, sw.truth)[0].mean() <= ape(fixed.xyz_rpy, sw.truth)[0].mean()


@pytest.mark.parametrize("given", [False, True])
def test_statics_rows_share_the_offset(robot, given):
    """The statics rows of a smoother that estimates dr_G (``StaticsTerms(share_com=True)``): their
    cost is the statics residual of a file whose centre of mass moved by dr_G, and their dr_G
    Jacobian (the Newton-Euler rows at rest) is its numerical derivative, with the robot's noise
    or given per-pose noise; the coupling blocks are J_pose^T J_c."""
    from cablepose.models.statics import statics_residual, statics_sigmas
    from cablepose.smoothing.physics import StaticsTerms

    rng = np.random.default_rng(7)
    X = random_workspace_poses(rng, 15)
    M4 = np.zeros((15, 4, 4))
    M4[:, :3, :3], M4[:, :3, 3], M4[:, 3, 3] = rotation_from_rpy(X[:, 3:]), X[:, :3], 1.0
    values = ChainValues.from_matrices(M4, np.zeros((15, 6))).with_globals(OFFSET)
    sig = np.tile(statics_sigmas(robot), (15, 1)) * rng.uniform(1, 3, (15, 1)) if given else None
    st = StaticsTerms(robot, 15, sig, share_com=True)
    moved = dataclasses.replace(robot, center_of_mass_m=robot.center_of_mass_m + OFFSET)
    want = statics_residual(moved, values.R, values.p, jacobians=True, sigmas=sig)
    assert want.valid.all() and (want.residual[:, 6:] > 0).any()
    assert st.cost(values) == pytest.approx(0.5 * np.sum(want.residual ** 2), rel=1e-12)
    Jc = st._com_jacobian(values, np.ones(15, dtype=bool))
    h = 1e-3  # linear in dr_G at a fixed pose: exact central differences away from an active-set change
    num = np.empty_like(Jc)
    same = np.ones(want.residual.shape, dtype=bool)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        up, dn = (statics_residual(dataclasses.replace(robot, center_of_mass_m=moved.center_of_mass_m + s * e),
                                   values.R, values.p, jacobians=False, sigmas=sig).residual for s in (1, -1))
        num[:, :, j] = (up - dn) / (2 * h)
        same &= ((up > 0) == (want.residual > 0)) & ((dn > 0) == (want.residual > 0))
    same[:, :6] = True
    np.testing.assert_allclose(Jc[same], num[same], rtol=1e-6, atol=1e-7 * np.abs(num).max())
    N = 15
    D, U, g = np.zeros((N, 12, 12)), np.zeros((N - 1, 12, 12)), np.zeros((N, 12))
    glob = GlobalBlocks.zeros(N, 12, 3)
    st.add_to_chain(values, D, U, g, glob)
    np.testing.assert_allclose(glob.C[:, :6], np.einsum("nri,nrj->nij", want.jacobian, Jc), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(glob.g, -np.einsum("nri,nr->i", Jc, want.residual), rtol=1e-9)
    assert PhysicsTerms([DynamicsTerms(robot, np.arange(N) * 0.01, estimate_com=True), st]).n_global == 3


def test_estimate_reports_the_offset_in_its_note_and_provenance(tmp_path, robot):
    """``cablepose estimate --mode smooth --dynamics``: the estimated offset and its std in the
    Estimate, the solver's note and the output's provenance (``physics``); without --dynamics the
    default statics rows' own offset."""
    import pandas as pd

    from cablepose.config import Config
    from cablepose.io.provenance import read_provenance
    from cablepose.pipeline import estimate_file
    from cablepose.sim.dynamics import simulate_swing

    from cablepose.api import estimate_options

    sw = simulate_swing(robot, 1.5, 100.0)
    Z = sw.clean + np.random.default_rng(2).normal(size=sw.clean.shape) * robot.channel_std
    log = tmp_path / "swing.csv"
    frame = pd.DataFrame(Z, columns=list(robot.channel_names))
    frame.insert(0, "t", sw.t)
    frame.to_csv(log, index=False)
    out = tmp_path / "est.csv"
    for dyn in (True, False):
        config: Config = estimate_options(mode="smooth", sensors="sli", dynamics=dyn, quiet=True)
        est, _ = estimate_file(log, str(out), config)
        meta = read_provenance(out)
        if dyn:
            assert set(est.physics) == {"com_offset_m", "com_offset_std_m", "com_prior_std_m", "dynamics_variance_factor",
                                        "com_offset_prior_chi2", "com_offset_role", "com_offset_axes",
                                        "stiction_widened_swivels", "stiction_rule"}
            assert est.physics["stiction_rule"]["stiction_tension_n"] == 30.0
            # x and y estimated; z at the file's value (offset 0, the prior's std)
            assert est.physics["com_offset_axes"] == "xy"
            assert est.physics["com_offset_m"][2] == 0.0
            assert est.physics["com_offset_std_m"][2] == robot.center_of_mass_std_m
            for k, v in est.physics.items():
                if isinstance(v, (str, dict)):
                    assert meta["physics"][k] == v
                else:
                    np.testing.assert_allclose(meta["physics"][k], v, rtol=1e-12)
            assert "centre-of-mass offset estimated" in est.note
            assert np.all(np.array(est.physics["com_offset_std_m"]) <= robot.center_of_mass_std_m)
        else:
            # without --dynamics the default statics rows estimate their own offset (issue 21:
            # a wrong centre of mass in the file is one bias), reported the same way
            assert est.physics["com_offset_axes"] == "xy"
            assert np.isnan(est.physics["dynamics_variance_factor"])
            assert meta["physics"]["com_offset_role"] == est.physics["com_offset_role"]
            np.testing.assert_allclose(meta["physics"]["com_offset_m"], est.physics["com_offset_m"], rtol=1e-12)
            assert "centre-of-mass offset estimated" in est.note


def test_offset_is_estimated_without_a_measured_tilt_too(robot):
    """sl (no AHRS), 8 s of the swing, the estimator's file off by (3, 4, 0) mm and +2% mass: the
    smoother estimates the offset's x and y here too (the swing's motion separates them from the
    tilt; on 3 s they did not yet): the file's error within 3 std, z at the file's value; the poses
    no worse than with the
    wrong file's centre of mass fixed (``dynamics_com=False``), which counts its error as white
    noise per interval."""
    from cablepose.evaluation import ape
    from cablepose.sim.dynamics import simulate_swing
    from cablepose.smoothing.smoother import smooth_trajectory

    sw = simulate_swing(robot, 8.0, 100.0)
    Z = sw.clean + np.random.default_rng(3).normal(size=sw.clean.shape) * robot.channel_std
    err = np.array([0.003, 0.004, 0.0])
    wrong = dataclasses.replace(robot, mass_kg=1.02 * robot.mass_kg, center_of_mass_m=robot.center_of_mass_m + err)
    a = smooth_trajectory(wrong, sw.t, Z, sensors="sl", dynamics=True)
    assert "not converged" not in a.stop_reason and a.physics["com_offset_axes"] == "xy"
    c, s = np.array(a.physics["com_offset_m"]), np.array(a.physics["com_offset_std_m"])
    assert (np.abs(c + err)[:2] <= 3 * s[:2]).all() and (s[:2] < 0.5 * robot.center_of_mass_std_m).all(), (c, s)
    assert c[2] == 0.0 and s[2] == robot.center_of_mass_std_m
    b = smooth_trajectory(wrong, sw.t, Z, sensors="sl", dynamics=True, dynamics_com=False)
    assert b.physics == {} and "centre-of-mass offset" not in b.stop_reason
    assert ape(a.xyz_rpy, sw.truth)[0].mean() <= ape(b.xyz_rpy, sw.truth)[0].mean()


def _quasi_static(robot, errors, seconds=10.0):
    from cablepose.sim.errors import load_errors, shipped_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    return simulate(robot, paper_trajectory(rate_hz=100.0, duration_s=seconds), load_errors(robot, shipped_errors(errors)),
                    seed=2)


def test_stiction_held_swivels_do_not_pull_the_offset(robot):
    """Quasi-static sl with ``realistic`` errors: two cables stay below 30 N and their swivels are
    held by stiction (one error correlated over the log). Counted as white noise they pulled the
    offset and the tilt with it (sl 2.09x the smoother's error without the dynamics on 20 s);
    their residuals' autocorrelation now widens them in the dynamics solve, and the dynamics is
    no worse than without it. With Gaussian errors on the same path the same cables are white:
    nothing is widened."""
    from cablepose.evaluation import ape
    from cablepose.smoothing.smoother import smooth_trajectory

    sim = _quasi_static(robot, "realistic")
    plain = smooth_trajectory(robot, sim.t, sim.measurements, sensors="sl")
    dyn = smooth_trajectory(robot, sim.t, sim.measurements, sensors="sl", dynamics=True)
    assert "widened" in dyn.stop_reason and "stiction" in dyn.stop_reason, dyn.stop_reason
    assert dyn.physics["stiction_widened_swivels"] == "sigma2,sigma4", dyn.physics
    e_plain, e_dyn = ape(plain.xyz_rpy, sim.truth), ape(dyn.xyz_rpy, sim.truth)
    assert e_dyn[0].mean() <= 1.03 * e_plain[0].mean() and e_dyn[1].mean() <= 1.03 * e_plain[1].mean()
    gauss = _quasi_static(robot, "table3_gaussian")
    g = smooth_trajectory(robot, gauss.t, gauss.measurements, sensors="sl", dynamics=True)
    assert "widened" not in g.stop_reason and g.physics["stiction_widened_swivels"] == "", g.stop_reason


def test_a_solve_that_moved_the_offset_far_is_followed_by_another(robot, monkeypatch):
    """Quasi-static sl, Table 3 Gaussian errors, the file's centre of mass (3, 4, 0) mm off: the
    dynamics solve moves the offset by many of its std, and the loose stop (DYNAMICS_STOP_SPREAD)
    ended it while the poses still followed. One more solve from there brings the poses closer to
    the solve without any stop rule than the single solve did."""
    import cablepose.smoothing.smoother as sm

    sim = _quasi_static(robot, "table3_gaussian")
    wrong = dataclasses.replace(robot, center_of_mass_m=robot.center_of_mass_m + np.array([0.003, 0.004, 0.0]))

    def run():
        return sm.smooth_trajectory(wrong, sim.t, sim.measurements, sensors="sl", dynamics=True).xyz_rpy[:, :3]

    now = run()
    monkeypatch.setattr(sm, "DYNAMICS_OFFSET_RESOLVE_CHI2", np.inf)
    single = run()
    monkeypatch.setattr(sm, "DYNAMICS_STOP_SPREAD", 0.0)
    full = run()
    d_now, d_single = np.linalg.norm(now - full, axis=1).mean(), np.linalg.norm(single - full, axis=1).mean()
    assert d_now < 0.85 * d_single, (d_now, d_single)  # 10 s log: 0.13 against 0.18 mm
