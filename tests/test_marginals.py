"""Chain marginals without gtsam.Marginals: Bayes-net and block-tridiagonal recursions."""

import gtsam
import numpy as np

from cablepose.smoothing.marginals import bayes_net_chain_covariances, block_tridiagonal_covariances
from cablepose.smoothing.motion import MotionPrior, motion_factors, pose_key, twist_key


def test_block_tridiagonal_recursion_equals_the_dense_inverse():
    rng = np.random.default_rng(0)
    N, s = 7, 4
    J = np.zeros((3 * N * s, N * s))
    for k in range(N):  # random chain factors: each couples states k and k+1
        r = slice(3 * s * k, 3 * s * k + 3 * s)
        J[r, s * k:s * k + s] = rng.normal(size=(3 * s, s))
        if k + 1 < N:
            J[r, s * k + s:s * k + 2 * s] = rng.normal(size=(3 * s, s))
    H = J.T @ J
    D = np.array([H[s * k:s * k + s, s * k:s * k + s] for k in range(N)])
    B = np.array([H[s * k:s * k + s, s * k + s:s * k + 2 * s] for k in range(N - 1)])
    C = np.linalg.inv(H)
    out = block_tridiagonal_covariances(D, B)
    for k in range(N):
        np.testing.assert_allclose(out[k], C[s * k:s * k + s, s * k:s * k + s], rtol=1e-9, atol=1e-12)
    with np.testing.assert_raises(np.linalg.LinAlgError):
        block_tridiagonal_covariances(-D, B)


def _wnoa_chain(N, rng):
    t = np.cumsum(rng.uniform(0.005, 0.02, N))
    g = motion_factors(t, MotionPrior(psd_rot=0.3, psd_trans=0.05))
    vals = gtsam.Values()
    for k in range(N):
        T = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.3, 3)), rng.normal(0, 1, 3))
        vals.insert(pose_key(k), T)
        vals.insert(twist_key(k), rng.normal(0, 0.5, 6))
        if k % 3 == 0:  # measurements of some poses
            g.add(gtsam.PriorFactorPose3(pose_key(k), T.retract(rng.normal(0, 0.01, 6)),
                                         gtsam.noiseModel.Diagonal.Sigmas(rng.uniform(0.001, 0.01, 6))))
    g.add(gtsam.PriorFactorVector(twist_key(0), np.zeros(6), gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
    return g, vals


def test_bayes_net_marginals_equal_gtsam_marginals():
    rng = np.random.default_rng(1)
    N = 40
    g, vals = _wnoa_chain(N, rng)
    keys = np.stack([pose_key(np.arange(N)), twist_key(np.arange(N))], axis=1)
    ordering = gtsam.Ordering()
    for k in keys.ravel():
        ordering.push_back(int(k))
    bn = g.linearize(vals).eliminateSequential(ordering)
    out = bayes_net_chain_covariances(bn, keys, chunk=7)  # several chunks
    marg = gtsam.Marginals(g, vals)
    for k in range(N):
        P = marg.marginalCovariance(pose_key(k))
        V = marg.marginalCovariance(twist_key(k))
        assert np.abs(out[k, :6, :6] - P).max() <= 1e-9 * np.abs(P).max()
        assert np.abs(out[k, 6:, 6:] - V).max() <= 1e-9 * np.abs(V).max()
        PV = marg.jointMarginalCovariance([pose_key(k), twist_key(k)]).fullMatrix()
        assert np.abs(out[k] - PV).max() <= 1e-9 * np.abs(PV).max()


def test_a_chain_longer_than_gtsams_stack_limit():
    """100,000 poses (gtsam.Marginals overflows the stack beyond about 85,000): a random walk
    with every pose measured; the interior marginal is the stationary value of a short chain."""

    def chain(N):
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        between = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
        meas = gtsam.noiseModel.Isotropic.Sigma(6, 0.02)
        for k in range(N):
            vals.insert(pose_key(k), gtsam.Pose3())
            g.add(gtsam.PriorFactorPose3(pose_key(k), gtsam.Pose3(), meas))
            if k:
                g.add(gtsam.BetweenFactorPose3(pose_key(k - 1), pose_key(k), gtsam.Pose3(), between))
        ordering = gtsam.Ordering()
        for k in range(N):
            ordering.push_back(pose_key(k))
        bn = g.linearize(vals).eliminateSequential(ordering)
        return bayes_net_chain_covariances(bn, pose_key(np.arange(N)))

    long = chain(100_000)
    short = chain(201)
    assert long.shape == (100_000, 6, 6) and np.isfinite(long).all()
    np.testing.assert_allclose(long[50_000], short[100], rtol=1e-9)
    np.testing.assert_allclose(long[-1], short[-1], rtol=1e-9)
