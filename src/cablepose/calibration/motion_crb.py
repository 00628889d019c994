"""Cramer-Rao bound of the calibration when the poses follow the smoother's WNOA motion prior.

:func:`cablepose.calibration.calibration_crb` is the bound of the arrowhead estimator, whose
poses are free per sample: the calibration's information is what is left of each sample's
calibration Jacobian after projecting out that sample's own 6 pose directions. When the poses
and body twists instead follow the smoother's white-noise-on-acceleration prior (the WNOA
factor of Barfoot et al., ``gtsam.WnoaMotionFactorPose3``, covariance
Q(dt) = [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) diag(q)), a pose perturbation that explains a
calibration error must also be a plausible motion, so the calibration may be better
determined. This module computes that bound on a simulated log, for the question of issue 9
whether a joint calibration with the motion prior could carry more information than the free
poses do.

Information (Gaussian, linearized at the truth): with the state x = (xi_k, varpi_k) per sample
(Pose3 tangent [omega, v] with GTSAM's retract, twist additive) and the calibration c,

    H = [[H_xx, H_xc], [H_cx, H_cc]],  H_xx = sum_k J_x,k^T J_x,k (measurements) + A^T A (WNOA),

and the bound is diag(S^-1) with S = H_cc + P^-1 - H_cx H_xx^-1 H_xc (P the calibration prior),
H_xx block tridiagonal (solved sparse). The measurement Jacobians, the stream rates of the
time offsets (the estimator's stencil along the true poses) and the prior are exactly those of
:func:`~cablepose.calibration.calibration_crb`, so the two bounds differ only in the pose
prior; as q grows the motion-prior bound tends to the free-pose one (tested).
"""

from __future__ import annotations

import numpy as np

from cablepose.calibration.params import Calibration, DEFAULT_GROUPS, default_prior, groups_for_sensors, \
    parameter_groups, parse_groups
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy

__all__ = ["calibration_crb_motion_prior", "time_shift_prior_check"]


def _measurement_blocks(robot, t, X, c, sensors, idx, rate_halfwidth_s):
    """Whitened measurement Jacobians at the truth: J_pose (N, m, 6), J_cal (N, m, A), as the
    free-pose bound builds them."""
    from cablepose.calibration.model import shift_delayed_streams
    from cablepose.calibration.solver import reading_rates, whitened_residuals, noise_free_readings

    use, R, p, Z = noise_free_readings(robot, t, X, c, sensors)
    rates = reading_rates(robot, t, R, p, c, use, rate_halfwidth_s)
    Zs, shift = shift_delayed_streams(robot, t, Z, c)
    _, mask, Jp, Jc, _ = whitened_residuals(robot, t, Zs, R, p, c - shift, use, rates, True)
    Jp = Jp * mask[..., None]
    return Jp, Jc[:, :, idx], use, R, p


def _wnoa_blocks(t, R, p, q):
    """Whitened WNOA factor Jacobians at the truth (poses R, p; twists from finite differences):
    (N-1, 12, 24) in the column order [xi_k, varpi_k, xi_k+1, varpi_k+1]."""
    import gtsam

    from cablepose.smoothing.motion import MotionPrior, initial_twists, motion_factors, pose_key, twist_key

    N = t.size
    M = np.zeros((N, 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = R, p, 1.0
    w = initial_twists(M, t)
    values = gtsam.Values()
    for k in range(N):
        values.insert(pose_key(k), gtsam.Pose3(gtsam.Rot3(R[k]), np.asarray(p[k], float)))
        values.insert(twist_key(k), np.asarray(w[k], float))
    gfg = motion_factors(t, MotionPrior(), q=q).linearize(values)
    out = np.zeros((N - 1, 12, 24))
    for i in range(gfg.size()):
        f = gfg.at(i)
        A, _ = f.jacobian()
        keys = list(f.keys())
        k0 = min(keys) // 2
        for j, key in enumerate(keys):
            col = 12 * (key // 2 - k0) + 6 * (key % 2)
            out[k0, :, col:col + 6] = A[:, 6 * j:6 * j + 6]
    return out


def calibration_crb_motion_prior(robot: Robot, t, truth_xyz_rpy, calibration_value, q, *, sensors: str = "sli",
                                 groups=DEFAULT_GROUPS, prior: Calibration | None = None,
                                 rate_halfwidth_s: float = 0.08, return_covariance: bool = False):
    """Cramer-Rao bound (std, full vector; NaN outside the requested groups) of the calibration
    when poses and body twists follow the WNOA prior with PSD ``q`` ((6,) or per interval
    (N-1, 6), e.g. ``SmoothResult.psd.q_intervals(t)``), linearized at the true poses (twists
    from their finite differences). Same measurement model, rates and prior as
    :func:`~cablepose.calibration.calibration_crb` (free poses). Every sample must have a
    finite true pose. ``return_covariance``: also the covariance (P, P), zero outside."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import splu
    from cablepose.calibration.solver import bound_output

    n = robot.n_cables
    t = np.asarray(t, dtype=float)
    X = np.asarray(truth_xyz_rpy, dtype=float)
    if not np.isfinite(X).all():
        raise ValueError("truth_xyz_rpy: every sample needs a finite pose (the motion prior links them all)")
    c = np.asarray(calibration_value, dtype=float)
    prior = default_prior(robot) if prior is None else prior
    requested = groups_for_sensors(parse_groups(groups), sensors)
    idx = np.flatnonzero(np.isin(parameter_groups(n), requested))
    Jp, Jc, _, R, p = _measurement_blocks(robot, t, X, c, sensors, idx, rate_halfwidth_s)
    N, A = t.size, idx.size
    Hpp = np.einsum("nmi,nmj->nij", Jp, Jp)
    Hpc = np.einsum("nmi,nma->nia", Jp, Jc)
    Hcc = np.einsum("nma,nmb->ab", Jc, Jc) + np.diag(1.0 / prior.prior_std[idx] ** 2)
    W = _wnoa_blocks(t, R, p, q)
    Hw = W.transpose(0, 2, 1) @ W  # (N-1, 24, 24)
    def block_entries(first, size, blocks):
        # (rows, cols) of square blocks of ``size`` starting at indices ``first``
        r = np.arange(size)
        rr = np.broadcast_to(first[:, None, None] + r[None, :, None], blocks.shape)
        cc = np.broadcast_to(first[:, None, None] + r[None, None, :], blocks.shape)
        return rr.ravel(), cc.ravel(), blocks.ravel()

    base6 = 12 * np.arange(N)
    r6 = np.arange(6)
    e1 = block_entries(12 * np.arange(N - 1), 24, Hw)
    e2 = block_entries(base6, 6, Hpp)
    rows, cols, vals = (np.concatenate([a, b]) for a, b in zip(e1, e2))
    D = 12 * N
    Hxx = coo_matrix((vals, (rows, cols)), shape=(D, D)).tocsc()
    Hxc = np.zeros((D, A))
    Hxc[(base6[:, None] + r6[None, :]).ravel()] = Hpc.reshape(N * 6, A)
    Y = splu(Hxx).solve(Hxc)
    S = Hcc - Hxc.T @ Y
    S = 0.5 * (S + S.T)
    cov = np.linalg.inv(S)
    return bound_output(cov, idx, n, return_covariance)


def time_shift_prior_check(t, truth_xyz_rpy, q, shift_samples: int = 1) -> dict:
    """How much the WNOA prior really penalizes a time shift of the true motion, against what
    the linearized bound assumes.

    A stationary motion prior cannot tell when a motion happened: the exact trajectory shifted
    by ``shift_samples`` samples (d = shift_samples dt, no interpolation) costs about what the
    truth costs (boundary terms only). The bound linearizes the absorption of a delay into the
    poses along x + d dx/dt, where the prior's curvature 0.5 d^2 |dx/dt|^2_Q^-1 is large: that
    curvature is the "information" the motion-prior bound adds to the time offsets. Returns the
    WNOA costs (0.5 chi^2) of the truth, of the exact shift, and the curvature term of the
    linearized shift (0.5 (c(x + d xdot) + c(x - d xdot)) - c(x)), all over the same N - 2 s
    samples, and d (s). Twists from finite differences of the poses, rates central
    differences over +-shift_samples."""
    import gtsam

    from cablepose.models.lie import retract, se3_log
    from cablepose.smoothing.motion import MotionPrior, initial_twists, motion_factors, pose_key, twist_key

    t = np.asarray(t, dtype=float)
    X = np.asarray(truth_xyz_rpy, dtype=float)
    s = int(shift_samples)
    N = t.size - 2 * s
    M = np.zeros((t.size, 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = rotation_from_rpy(X[:, 3:]), X[:, :3], 1.0
    w = initial_twists(M, t)
    tt = t[s:s + N]
    graph = motion_factors(tt, MotionPrior(), q=q)

    def cost(R, p, tw):
        v = gtsam.Values()
        for k in range(N):
            v.insert(pose_key(k), gtsam.Pose3(gtsam.Rot3(R[k]), np.asarray(p[k], float)))
            v.insert(twist_key(k), np.asarray(tw[k], float))
        return float(graph.error(v))

    mid = slice(s, s + N)
    R0, p0, w0 = M[mid, :3, :3], M[mid, :3, 3], w[mid]
    c0 = cost(R0, p0, w0)
    c_shift = cost(M[2 * s:, :3, :3], M[2 * s:, :3, 3], w[2 * s:])
    inv = np.linalg.inv(M[mid])
    fwd, bwd = inv @ M[2 * s:], inv @ M[:N]
    xi = 0.5 * (se3_log(fwd[:, :3, :3], fwd[:, :3, 3]) - se3_log(bwd[:, :3, :3], bwd[:, :3, 3]))  # d dx/dt
    wd = 0.5 * (w[2 * s:] - w[:N])
    Rp, pp = retract(R0, p0, xi)
    Rm, pm = retract(R0, p0, -xi)
    curvature = 0.5 * (cost(Rp, pp, w0 + wd) + cost(Rm, pm, w0 - wd)) - c0
    return {"d_s": float(s * np.median(np.diff(t))), "cost_truth": c0, "cost_exact_shift": c_shift,
            "exact_shift_change": c_shift - c0, "linearized_curvature": float(curvature)}
