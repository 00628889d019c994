"""The smoother's statics rows (default ``statics="auto"``, no dynamics factor) with a wrong centre
of mass in the robot file (issue 21): the rows share one estimated centre-of-mass offset of the
whole log (platform x and y, prior N(0, the file's ``center_of_mass_std_m``)). Counted as white
noise per row, a file 1 std off (+2% mass, (3, 4, 0) mm) made a 20 s quasi-static Table 3 Gaussian
sl log 0.38 cm / 1.16 deg off, against 0.061 cm / 0.29 deg without the statics rows, with a std
covering 2% of the rows (docs/physics.md, "A wrong centre of mass in the robot file")."""

import dataclasses

import numpy as np
import pytest

from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.statics import statics_sigmas

from conftest import random_workspace_poses

pytest.importorskip("numba")

from cablepose.smoothing import physics  # noqa: E402
from cablepose.smoothing.chain import GlobalBlocks  # noqa: E402


class _Values:
    def __init__(self, R, p, c):
        self.R, self.p, self.c = R, p, c


def _values(robot, N, seed):
    rng = np.random.default_rng(seed)
    X = random_workspace_poses(rng, N)
    X[5] = np.nan  # no pose: the cable model is invalid there
    c = np.array([0.004, -0.003])
    return rng, _Values(np.ascontiguousarray(rotation_from_rpy(X[:, 3:])), np.ascontiguousarray(X[:, :3]), c)


@pytest.mark.parametrize("with_sigmas", [False, True])
def test_compiled_shared_offset_blocks_equal_the_numpy_rows(robot, with_sigmas, monkeypatch):
    """The compiled pass with the offset's columns (``chain_kernels.statics_assemble_com``)
    against the numpy rows and their offset Jacobian (the Newton-Euler rows at rest,
    ``StaticsTerms._com_jacobian``): pose blocks, coupling blocks, the offset's own block and
    right-hand side, cost; the penalty on and off."""
    N = 40
    rng, values = _values(robot, N, 3)
    sig = None
    if with_sigmas:
        sig = statics_sigmas(robot) * rng.uniform(1.0, 5.0, (N, 1))
        sig[[3, 17]] = np.inf
    for penalty in (True, False):
        out = {}
        for kind in ("numba", "numpy"):
            if kind == "numpy":
                monkeypatch.setattr(physics, "available", lambda: False)
            terms = physics.StaticsTerms(robot, N, sig, share_com=True, com_axes=(0, 1), own_prior=True)
            terms.penalty = penalty
            D, g = np.zeros((N, 12, 12)), np.zeros((N, 12))
            glob = GlobalBlocks.zeros(N, 12, 2)
            cost = terms.add_to_chain(values, D, None, g, glob)
            out[kind] = (cost, terms.cost(values), D, g, glob.C, glob.H, glob.g, terms.invalid)
            monkeypatch.undo()
        a, b = out["numba"], out["numpy"]
        assert a[0] == pytest.approx(b[0], rel=1e-10)
        assert a[1] == pytest.approx(b[1], rel=1e-10)
        assert a[7] == b[7] >= 1
        for x, y in zip(a[2:7], b[2:7]):
            np.testing.assert_allclose(x, y, rtol=1e-8, atol=1e-9 * np.abs(y).max())
        assert np.abs(a[4]).max() > 0  # the offset is coupled to the poses


def test_shared_offset_gradient_is_the_numerical_derivative(robot):
    """-d cost / d c (central differences of the compiled cost, the prior included) equals the
    offset's right-hand side of the compiled blocks; its information is positive definite."""
    N = 30
    _, values = _values(robot, N, 5)
    terms = physics.StaticsTerms(robot, N, share_com=True, com_axes=(0, 1), own_prior=True)
    glob = GlobalBlocks.zeros(N, 12, 2)
    terms.add_to_chain(values, np.zeros((N, 12, 12)), None, np.zeros((N, 12)), glob)
    h = 1e-7
    num = np.empty(2)
    for j in range(2):
        c0 = values.c.copy()
        values.c = c0 + h * np.eye(2)[j]
        up = terms.cost(values)
        values.c = c0 - h * np.eye(2)[j]
        down = terms.cost(values)
        values.c = c0
        num[j] = -(up - down) / (2 * h)
    np.testing.assert_allclose(glob.g, num, rtol=1e-5, atol=1e-6 * np.abs(num).max())
    assert np.all(np.linalg.eigvalsh(glob.H) > 0)
    # the prior alone: 1 / std^2 on the diagonal
    assert glob.H[0, 0] >= 1.0 / robot.center_of_mass_std_m**2


def _quasi_static(robot, seconds, seed=1):
    from cablepose.sim.errors import load_errors, shipped_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    return simulate(robot, paper_trajectory(rate_hz=100.0, duration_s=seconds),
                    load_errors(robot, shipped_errors("table3_gaussian")), seed=seed)


def test_a_wrong_centre_of_mass_is_no_confident_wrong_answer(robot):
    """Quasi-static path, Table 3 Gaussian errors, sl, the robot file +2% mass and (3, 4, 0) mm off
    (1 std of the declared 5 mm): the default smoother's statics rows (auto) are within 3% of the
    smoother without them in position, and its std covers the error (3-std coverage of every axis
    >= 95%). Counted as white noise per row (``statics_com=False``, the behaviour before) the
    same log was several times worse, its std covering few rows."""
    from cablepose.evaluation import ape
    from cablepose.smoothing.params import SmootherParams
    from cablepose.smoothing.smoother import smooth_trajectory

    sim = _quasi_static(robot, 12.0)
    wrong = dataclasses.replace(robot, mass_kg=1.02 * robot.mass_kg,
                                center_of_mass_m=robot.center_of_mass_m + np.array([0.003, 0.004, 0.0]))
    kw = dict(sensors="sl", marginals=True)
    off = smooth_trajectory(wrong, sim.t, sim.measurements, params=SmootherParams(**kw))
    auto = smooth_trajectory(wrong, sim.t, sim.measurements,
                             params=SmootherParams(statics=True, statics_motion=True, **kw))
    white = smooth_trajectory(wrong, sim.t, sim.measurements,
                              params=SmootherParams(statics=True, statics_motion=True, statics_com=False, **kw))
    e_off, e_auto, e_white = (ape(r.xyz_rpy, sim.truth)[0].mean() for r in (off, auto, white))
    assert e_auto <= 1.03 * e_off, (e_auto, e_off)
    assert e_white > 2.0 * e_off, (e_white, e_off)  # the old rows: the test fails on them

    def coverage(res):
        err = res.xyz_rpy - sim.truth
        err[:, 3:] = (err[:, 3:] + np.pi) % (2 * np.pi) - np.pi
        sd = res.pose_std()  # x, y, z, roll, pitch, yaw (m, rad)
        return (np.abs(err) <= 3 * sd).mean(axis=0)

    assert coverage(auto).min() >= 0.95, coverage(auto)
    assert coverage(white).min() < 0.5, coverage(white)
    # the offset is said and recorded: the file's error (-3, -4) mm within a few of its std
    com = np.asarray(auto.physics["com_offset_m"])
    std = np.asarray(auto.physics["com_offset_std_m"])
    assert np.all(np.abs(com[:2] - [-0.003, -0.004]) <= 4 * std[:2] + 1e-4), (com, std)
    assert "centre-of-mass offset estimated" in auto.stop_reason


def test_forward_and_backward_passes_are_block_solve():
    """The Schur complement's passes: the forward pass over [g, C] and the backward pass give
    block_solve's values bit for bit, column by column."""
    from cablepose.smoothing import chain_kernels as ck

    rng = np.random.default_rng(2)
    N, s = 30, 12
    A = rng.standard_normal((N, s, s))
    D = A @ A.transpose(0, 2, 1) + 20 * np.eye(s)
    U = 0.3 * rng.standard_normal((N - 1, s, s))
    L, Mt = D.copy(), U.copy()
    assert ck.block_cholesky(L, Mt, 1e-12)[0] < 0
    B = rng.standard_normal((N, s, 3))
    Y = ck.block_forward_multi(L, Mt, B)
    for c in range(3):
        x = ck.block_backward(L, Mt, np.ascontiguousarray(Y[:, :, c]))
        assert np.array_equal(x, ck.block_solve(L, Mt, np.ascontiguousarray(B[:, :, c])))
