"""The default smoother's fast paths (issue 19's speed) against the reference paths kept here:
the statics rows assembled in one compiled pass (``StaticsTerms`` through
``chain_kernels.statics_assemble``: no Jacobians for the cost, J^T J and -J^T r added in place)
against the rows of ``statics_residual_rows`` and numpy's products; the block Cholesky with its
loops reordered against the previous loops; the chi-square quantiles from ``scipy.special``
against ``scipy.stats``; and a default smooth of a small realistic log on all the fast paths
against the same run on the reference ones."""

import numpy as np
import pandas as pd
import pytest

from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.statics import statics_sigmas

from conftest import random_workspace_poses

pytest.importorskip("numba")

from cablepose.smoothing import chain_kernels as ck  # noqa: E402
from cablepose.smoothing import physics  # noqa: E402


def _reference_statics_cost(self, values):
    """StaticsTerms.cost before the compiled pass: every row's residual, then numpy's sum."""
    res = physics._statics_residual(self._robot(values), values.R, values.p, jacobians=False, sigmas=self.sigmas)
    r = np.where((res.valid & self.on)[:, None], res.residual, 0.0)
    return 0.5 * float(np.sum(r * r)) + _reference_prior_cost(self, values)


def _reference_prior_cost(self, values):
    c = getattr(values, "c", None)
    if not (self.own_prior and c is not None and len(c)):
        return 0.0
    return 0.5 * float(np.sum(np.asarray(c) ** 2)) / self.robot.center_of_mass_std_m**2


def _reference_statics_add(self, values, D, U, g, glob=None):
    """StaticsTerms.add_to_chain before the compiled pass: the rows' Jacobians as an array, J^T J
    and J^T r by einsum; with the shared centre-of-mass offset its columns from the numpy model's
    ``com_jacobian`` and its prior (``own_prior``)."""
    from cablepose.models.statics import statics_residual

    shared = glob is not None and self._shares(values)
    if shared:  # the numpy model (the compiled rows have no offset Jacobian)
        res = statics_residual(self._robot(values), values.R, values.p, jacobians=True,
                               tension_floor_n=0.0 if self.penalty else -np.inf, sigmas=self.sigmas,
                               com_jacobian=True)
    else:
        res = physics._statics_residual(self._robot(values), values.R, values.p, jacobians=True,
                                        tension_floor_n=0.0 if self.penalty else -np.inf, sigmas=self.sigmas)
    ok = res.valid & self.on
    self.invalid = int((~res.valid & self.on).sum())
    r = np.where(ok[:, None], res.residual, 0.0)
    J = np.where(ok[:, None, None], res.jacobian, 0.0)
    D[:, :6, :6] += np.einsum("nri,nrj->nij", J, J)
    g[:, :6] -= np.einsum("nri,nr->ni", J, r)
    if shared:
        G = self.n_global
        Jc = np.where(ok[:, None, None], res.com_jacobian[:, :, list(self.com_axes)], 0.0)
        glob.C[:, :6, :G] += np.einsum("nri,nrj->nij", J, Jc)
        glob.H[:G, :G] += np.einsum("nri,nrj->ij", Jc, Jc)
        glob.g[:G] -= np.einsum("nri,nr->i", Jc, r)
        if self.own_prior:
            glob.H[:G, :G] += np.eye(G) / self.robot.center_of_mass_std_m**2
            glob.g[:G] -= np.asarray(values.c) / self.robot.center_of_mass_std_m**2
    return 0.5 * float(np.sum(r * r)) + _reference_prior_cost(self, values)


def _reference_block_cholesky(D, U, min_pivot):
    """The block Cholesky's previous loops (an entry's sums in the same order), in Python."""
    N, s = D.shape[0], D.shape[1]
    Dl, Ul = D.tolist(), U.tolist()
    worst = np.inf
    for k in range(N):
        Dk = Dl[k]
        diag0 = [Dk[i][i] for i in range(s)]
        if k > 0:
            Mt = Ul[k - 1]
            for i in range(s):
                for j in range(i + 1):
                    acc = 0.0
                    for a in range(s):
                        acc += Mt[a][i] * Mt[a][j]
                    Dk[i][j] -= acc
                    if j != i:
                        Dk[j][i] -= acc
        ratio = np.inf  # ck._chol, unchanged
        for j in range(s):
            acc = Dk[j][j]
            for q in range(j):
                acc -= Dk[j][q] * Dk[j][q]
            rj = acc / diag0[j] if diag0[j] > 0 else -1.0
            ratio = min(ratio, rj)
            if not acc > 0:
                ratio = -1.0
                break
            ljj = float(np.sqrt(acc))
            Dk[j][j] = ljj
            for i in range(j + 1, s):
                acc = Dk[i][j]
                for q in range(j):
                    acc -= Dk[i][q] * Dk[j][q]
                Dk[i][j] = acc / ljj
            for i in range(j):
                Dk[i][j] = 0.0
        worst = min(worst, ratio)
        if not ratio > min_pivot:
            D[:], U[:] = np.array(Dl), np.array(Ul)
            return k, ratio
        if k < N - 1:
            Uk = Ul[k]
            for c in range(s):
                for i in range(s):
                    acc = Uk[i][c]
                    for a in range(i):
                        acc -= Dk[i][a] * Uk[a][c]
                    Uk[i][c] = acc / Dk[i][i]
    D[:], U[:] = np.array(Dl), np.array(Ul)
    return -1, worst


def _spd_chain(rng, N, s=12):
    scale = np.geomspace(1e-3, 1e4, s)
    D = np.zeros((N, s, s))
    U = np.zeros((N - 1, s, s))
    for k in range(N - 1):
        A = rng.standard_normal((2 * s, 2 * s)) * np.tile(scale, 2)
        H = A.T @ A
        D[k] += H[:s, :s]
        D[k + 1] += H[s:, s:]
        U[k] = H[:s, s:]
    D += np.diag(scale**2)[None] * 1e-3
    return D, U


def test_block_cholesky_equals_its_previous_loops_to_the_bit():
    rng = np.random.default_rng(19)
    D, U = _spd_chain(rng, 7)
    L, Mt = D.copy(), U.copy()
    Lr, Mr = D.copy(), U.copy()
    assert ck.block_cholesky(L, Mt, 1e-13) == _reference_block_cholesky(Lr, Mr, 1e-13)
    np.testing.assert_array_equal(L, Lr)
    np.testing.assert_array_equal(Mt, Mr)
    # an indeterminate block: the same block named
    D[3] = 0.0
    U[2] = 0.0
    U[3] = 0.0
    assert ck.block_cholesky(D.copy(), U.copy(), 1e-13)[0] == _reference_block_cholesky(D.copy(), U.copy(), 1e-13)[0] \
        == 3


class _Values:
    def __init__(self, R, p):
        self.R, self.p = R, p


@pytest.mark.parametrize("with_sigmas", [False, True])
def test_compiled_statics_rows_equal_the_reference_rows(robot, with_sigmas):
    """Cost and blocks of the compiled pass against the rows of statics_residual_rows and numpy's
    products: the declared or per-row sigmas (rows without statics: inf), an invalid pose, the
    penalty on and off, the invalid count."""
    rng = np.random.default_rng(7)
    N = 40
    X = random_workspace_poses(rng, N)
    X[5] = np.nan  # no pose: the cable model is invalid there
    values = _Values(np.ascontiguousarray(rotation_from_rpy(X[:, 3:])), np.ascontiguousarray(X[:, :3]))
    sig = None
    if with_sigmas:
        sig = statics_sigmas(robot) * rng.uniform(1.0, 5.0, (N, 1))
        sig[[3, 17]] = np.inf  # no statics rows there
    terms = physics.StaticsTerms(robot, N, sig)
    ref = physics.StaticsTerms(robot, N, sig)
    for penalty in (True, False):
        terms.penalty = ref.penalty = penalty
        c_new, c_ref = terms.cost(values), _reference_statics_cost(ref, values)
        assert c_new == pytest.approx(c_ref, rel=1e-12)
        D, g = rng.standard_normal((N, 12, 12)), rng.standard_normal((N, 12))
        Dr, gr = D.copy(), g.copy()
        a_new = terms.add_to_chain(values, D, None, g)
        a_ref = _reference_statics_add(ref, values, Dr, None, gr)
        assert a_new == pytest.approx(a_ref, rel=1e-12)
        assert terms.invalid == ref.invalid >= 1
        np.testing.assert_allclose(D, Dr, rtol=1e-12, atol=1e-12 * np.abs(Dr).max())
        np.testing.assert_allclose(g, gr, rtol=1e-12, atol=1e-12 * np.abs(gr).max())


def test_chi_square_quantiles_from_scipy_special_equal_scipy_stats():
    """The smoother's gates, the rows' consistency check and the q's upper bound take their
    quantiles from scipy.special (scipy.stats' import costs about 0.5 s): the same values."""
    from scipy.special import chdtri, gammaincinv
    from scipy.stats import chi2

    from cablepose.smoothing.params import DEFAULT_GATE_PROBABILITY
    from cablepose.smoothing.smoother import COM_PRIOR_P
    from cablepose.smoothing.statuses import CONSISTENCY_PROBABILITY, inconsistent_whitened

    for p in (DEFAULT_GATE_PROBABILITY, COM_PRIOR_P, 1e-3, 1e-4):
        for dof in (1, 2, 3, 12):
            assert chdtri(dof, p) == chi2.isf(p, dof)
    dof = np.arange(1, 16)
    np.testing.assert_array_equal(2.0 * gammaincinv(dof / 2.0, 1.0 - CONSISTENCY_PROBABILITY),
                                  chi2.ppf(1.0 - CONSISTENCY_PROBABILITY, dof))
    for confidence in (0.9, 0.95, 0.99):
        assert 2.0 * gammaincinv(0.5, 2 * confidence - 1) == chi2.ppf(2 * confidence - 1, 1)
    # the check itself: a row just beyond / within its chi-square limit
    lim = chi2.ppf(1.0 - CONSISTENCY_PROBABILITY, 4)
    u = np.full((2, 11), np.nan)
    u[:, :4] = np.sqrt(lim / 4.0)
    u[0, :4] *= 1.0 + 1e-9
    u[1, :4] *= 1.0 - 1e-9
    assert list(inconsistent_whitened(u)) == [True, False]


def test_default_smooth_equals_the_reference_paths(robot, tmp_path, monkeypatch):
    """A default smooth (statics rows on, q from the data, the gates) of a small realistic
    log at 20 Hz on the fast paths gives the table of the reference paths."""
    import cablepose
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import save_simulation, simulate
    from cablepose.sim.trajectories import paper_trajectory
    from cablepose.smoothing import chain

    log = tmp_path / "rt20.parquet"
    save_simulation(robot, simulate(robot, paper_trajectory(rate_hz=20.0, duration_s=12.0),
                                    load_errors(robot, "realistic"), seed=3), log)
    fast = cablepose.estimate(log, mode="smooth")
    with monkeypatch.context() as m:
        m.setattr(physics.StaticsTerms, "cost", _reference_statics_cost)
        m.setattr(physics.StaticsTerms, "add_to_chain", _reference_statics_add)
        m.setattr(chain.ck, "block_cholesky", _reference_block_cholesky)
        calls = []
        orig = physics._statics_residual
        m.setattr(physics, "_statics_residual", lambda *a, **k: calls.append(1) or orig(*a, **k))
        calls_com = []
        ref_add = _reference_statics_add
        m.setattr(physics.StaticsTerms, "add_to_chain",
                  lambda self, values, D, U, g, glob=None: (calls_com.append(1) if glob is not None else None)
                  or ref_add(self, values, D, U, g, glob))
        ref = cablepose.estimate(log, mode="smooth")
    assert calls  # the statics rows ran (on the reference path)
    assert calls_com  # with the shared centre-of-mass offset
    assert len(fast) == len(ref) == 241
    num = [c for c in fast.columns if fast[c].dtype.kind == "f"]
    pd.testing.assert_frame_equal(fast.drop(columns=num), ref.drop(columns=num))
    for c in num:
        np.testing.assert_allclose(fast[c].to_numpy(), ref[c].to_numpy(), rtol=0, atol=1e-9, err_msg=c)
