"""Statics of a UACDPR and the inverse geometrico-static problem (SPEC section 6).

Cable unit vector on the platform t_i = (b_i - a_i) / ||b_i - a_i||. Equilibrium:
    sum_i tau_i t_i + m g = 0,  sum_i tau_i (R a'_i) x t_i + (R r_G) x m g = 0,
i.e. W(zeta) tau + w_g(zeta) = 0 with the wrench matrix W (6 x n). Given the robot's
controlled coordinates (x, y, z, yaw for the 4-cable prototype), the remaining 6 - n pose
coordinates and the n tensions solve these 6 equations: damped Newton, vectorized over
samples, with continuation along a path for samples the default start does not reach.
Non-convergence and slack (negative) tensions are reported, never hidden.
The wrench matrix, gravity wrench and least-squares tensions are
:mod:`cablepose.models.statics`' (re-exported here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.robot import CONTROLLABLE, Robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.tensions import distribute_tensions

# the wrench model is shared with the estimators' statics factor (issue 21): it lives in models
from cablepose.models.statics import (  # noqa: F401 - re-exported
    GRAVITY_MPS2,
    cable_unit_vectors,
    gravity_wrench,
    tensions_at,
    wrench_matrix,
)

__all__ = [
    "GRAVITY_MPS2",
    "cable_unit_vectors",
    "wrench_matrix",
    "gravity_wrench",
    "equilibrium_residual",
    "StaticsResult",
    "solve_statics",
    "tensions_at",
]

def _rp(xyz_rpy):
    X = np.atleast_2d(np.asarray(xyz_rpy, dtype=float))
    return rotation_from_rpy(X[:, 3:]), X[:, :3]


def equilibrium_residual(robot: Robot, xyz_rpy, tensions_n) -> np.ndarray:
    """W tau + w_g (N, 6), in N and N m."""
    R, p = _rp(xyz_rpy)
    W, _ = wrench_matrix(robot, R, p)
    return np.einsum("nij,nj->ni", W, np.atleast_2d(tensions_n)) + gravity_wrench(robot, R)


@dataclass(frozen=True, eq=False)
class StaticsResult:
    """Equilibrium poses of N samples."""

    xyz_rpy: np.ndarray  # (N, 6)
    tensions_n: np.ndarray  # (N, n)
    residual: np.ndarray  # (N,) ||W tau + w_g||
    converged: np.ndarray  # (N,) residual <= tol within the iteration limit
    iterations: np.ndarray  # (N,)
    valid_geometry: np.ndarray  # (N,)

    @property
    def slack(self) -> np.ndarray:
        """Samples with a negative tension (a cable cannot push)."""
        return (self.tensions_n < 0).any(axis=1)

    def in_workspace(self, robot: Robot) -> np.ndarray:
        """Converged, valid, and every tension within [tension_min_n, tension_max_n]."""
        t = self.tensions_n
        ok = (t >= robot.tension_min_n) & (t <= robot.tension_max_n)
        return self.converged & self.valid_geometry & ok.all(axis=1)


def _free_indices(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    ctrl = np.array([CONTROLLABLE.index(c) for c in robot.controlled_coordinates])
    free = np.array([i for i in range(6) if i not in ctrl], dtype=int)
    return ctrl, free


def _F(robot, q, tau):
    R, p = _rp(q)
    W, valid = wrench_matrix(robot, R, p)
    return np.einsum("nij,nj->ni", W, tau) + gravity_wrench(robot, R), W, valid


def _newton(robot, q, tau, free, tol, max_iter, block=4096):
    """Damped Newton on blocks of samples (keeps the temporaries in cache)."""
    N = q.shape[0]
    if N <= block:
        return _newton_block(robot, q, tau, free, tol, max_iter)
    outs = [_newton_block(robot, q[s : s + block], tau[s : s + block], free, tol, max_iter) for s in range(0, N, block)]
    return tuple(np.concatenate([o[k] for o in outs]) for k in range(5))


def _newton_block(robot, q, tau, free, tol, max_iter, fd_step=1e-7, max_angle_step=0.05):
    N = q.shape[0]
    iters = np.zeros(N, dtype=int)
    F, W, valid = _F(robot, q, tau)
    norm = np.linalg.norm(F, axis=1)
    active = np.flatnonzero(valid & (norm > tol))
    for _ in range(max_iter):
        if active.size == 0:
            break
        qa, ta = q[active], tau[active]
        # dF/dq_free by forward differences (Newton then converges at a rate ~fd_step), dF/dtau = W
        J = np.empty((active.size, 6, 6))
        nf = free.size
        for k, j in enumerate(free):
            qp = qa.copy()
            qp[:, j] += fd_step
            J[:, :, k] = (_F(robot, qp, ta)[0] - F[active]) / fd_step
        J[:, :, nf:] = W[active]
        try:
            du = np.linalg.solve(J, -F[active][..., None])[..., 0]
        except np.linalg.LinAlgError:
            du = np.stack([np.linalg.lstsq(Ji, -Fi, rcond=None)[0] for Ji, Fi in zip(J, F[active])])
        # damping: at most max_angle_step on the free coordinates, then halve the step until
        # ||F|| decreases (vectorized backtracking); keeps Newton on the branch it starts on
        big = np.abs(du[:, :nf]).max(axis=1)
        alpha = np.minimum(1.0, max_angle_step / np.maximum(big, 1e-300))
        pending = np.arange(active.size)
        new_q, new_t = qa.copy(), ta.copy()
        new_F, new_W, new_valid = F[active].copy(), W[active].copy(), valid[active].copy()
        for _half in range(12):
            if pending.size == 0:
                break
            cq = qa[pending].copy()
            cq[:, free] += alpha[pending, None] * du[pending, :nf]
            ct = ta[pending] + alpha[pending, None] * du[pending, nf:]
            cF, cW, cv = _F(robot, cq, ct)
            ok = cv & (np.linalg.norm(cF, axis=1) < (1 - 1e-4 * alpha[pending]) * norm[active[pending]])
            ok |= _half == 11  # accept the smallest step rather than stall
            acc = pending[ok]
            new_q[acc], new_t[acc], new_F[acc], new_W[acc], new_valid[acc] = cq[ok], ct[ok], cF[ok], cW[ok], cv[ok]
            pending = pending[~ok]
            alpha[pending] *= 0.5
        q[active], tau[active], F[active], W[active], valid[active] = new_q, new_t, new_F, new_W, new_valid
        norm[active] = np.linalg.norm(F[active], axis=1)
        iters[active] += 1
        active = active[valid[active] & (norm[active] > tol) & np.isfinite(norm[active])]
    return q, tau, norm, iters, valid


def _fully_controlled(robot: Robot, q: np.ndarray) -> StaticsResult:
    """Every pose coordinate controlled (n >= 6): tensions from :func:`distribute_tensions`."""
    R, p = _rp(q)
    W, valid = wrench_matrix(robot, R, p)
    wg = gravity_wrench(robot, R)
    tau, _ = distribute_tensions(W, -wg, robot.tension_min_n, robot.tension_max_n)
    resid = np.linalg.norm(np.einsum("nij,nj->ni", W, np.nan_to_num(tau)) + wg, axis=1)
    conv = valid & np.isfinite(tau).all(axis=1) & (resid <= 1e-8 * max(1.0, robot.mass_kg))
    return StaticsResult(q, tau, resid, conv, np.zeros(q.shape[0], dtype=int), valid)


def solve_statics(
    robot: Robot,
    controlled,
    initial=None,
    *,
    tol: float = 1e-10,
    max_iterations: int = 30,
    continuation: bool = True,
    path_spacing_m: float | None = None,
    neighbour_m: float = 0.05,
) -> StaticsResult:
    """Inverse geometrico-static problem at N samples of the controlled coordinates.

    ``controlled``: (N, k) in the order of ``robot.controlled_coordinates`` (m, rad).
    ``initial``: optional (N, 6) starting poses (default: free coordinates 0, i.e. the
    platform level; the step limit keeps Newton on the branch it starts on).

    ``path_spacing_m``: for samples along a continuous path: solve key samples about this far
    apart along the path first, then start every other sample from the interpolation of the
    keys (far fewer Newton iterations on dense paths); a sample whose solution lands far from
    its interpolated start (another branch) is solved again from the default start.

    Continuation: a sample that does not converge is restarted from the nearest converged
    sample along the sequence, if that one is within ``neighbour_m`` (controlled x, y, z).
    """
    C = np.atleast_2d(np.asarray(controlled, dtype=float))
    ctrl, free = _free_indices(robot)
    if C.shape[1] != ctrl.size:
        raise ValueError(f"controlled: expected {ctrl.size} columns {robot.controlled_coordinates}, got {C.shape[1]}")
    N = C.shape[0]
    q = np.zeros((N, 6)) if initial is None else np.array(initial, dtype=float).reshape(N, 6)
    q[:, ctrl] = C
    if free.size == 0:  # n >= 6: the pose is given, the tensions are a distribution inside limits
        return _fully_controlled(robot, q)
    pos_cols = [k for k, c in enumerate(robot.controlled_coordinates) if c in ("x", "y", "z")]
    P = C[:, pos_cols]
    interpolated = None
    if path_spacing_m is not None and initial is None and N > 2:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
        bins = np.floor(s / path_spacing_m)
        keys = np.unique(np.r_[np.flatnonzero(np.r_[True, np.diff(bins) > 0]), N - 1])
        if keys.size < N / 2:
            key_res = solve_statics(robot, C[keys], tol=tol, max_iterations=max_iterations, continuation=continuation,
                                    neighbour_m=max(neighbour_m, 2 * path_spacing_m))
            ok = key_res.converged
            if ok.any():
                for j in free:
                    q[:, j] = np.interp(s, s[keys[ok]], key_res.xyz_rpy[ok, j])
                interpolated = q[:, free].copy()
    tau, _ = tensions_at(robot, q)
    q, tau, norm, iters, valid = _newton(robot, q, tau, free, tol, max_iterations)
    if interpolated is not None:  # a jump to another branch: solve again from the default start
        jumped = np.flatnonzero(np.abs(q[:, free] - interpolated).max(axis=1) > 0.05)
        if jumped.size:
            q0 = np.zeros((jumped.size, 6))
            q0[:, ctrl] = C[jumped]
            t0, _ = tensions_at(robot, q0)
            q0, t0, n0, i0, v0 = _newton(robot, q0, t0, free, tol, max_iterations)
            q[jumped], tau[jumped], norm[jumped], valid[jumped] = q0, t0, n0, v0
            iters[jumped] += i0
    conv = valid & (norm <= tol)
    rounds = 0
    while continuation and not conv.all() and conv.any() and rounds < 50:
        rounds += 1
        good = np.flatnonzero(conv)
        bad = np.flatnonzero(~conv)
        right = good[np.clip(np.searchsorted(good, bad), 0, good.size - 1)]
        left = good[np.clip(np.searchsorted(good, bad) - 1, 0, good.size - 1)]
        nearest = np.where(np.abs(left - bad) < np.abs(right - bad), left, right)
        close = np.linalg.norm(P[nearest] - P[bad], axis=1) <= neighbour_m
        bad, nearest = bad[close], nearest[close]
        if not bad.size:
            break
        q2 = q[nearest].copy()
        q2[:, ctrl] = C[bad]
        t2 = tau[nearest].copy()
        q2, t2, n2, i2, v2 = _newton(robot, q2, t2, free, tol, max_iterations)
        fixed = v2 & (n2 <= tol)
        if not fixed.any():
            break
        q[bad[fixed]], tau[bad[fixed]], norm[bad[fixed]], valid[bad[fixed]] = q2[fixed], t2[fixed], n2[fixed], v2[fixed]
        iters[bad] += i2
        conv = valid & (norm <= tol)
    return StaticsResult(q, tau, norm, conv, iters, valid)
