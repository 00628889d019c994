"""Statics of a UACDPR and the inverse geometrico-static problem (SPEC section 6).

Cable unit vector on the platform t_i = (b_i - a_i) / ||b_i - a_i||. Equilibrium:
    sum_i tau_i t_i + m g = 0,  sum_i tau_i (R a'_i) x t_i + (R r_G) x m g = 0,
i.e. W(zeta) tau + w_g(zeta) = 0 with the wrench matrix W (6 x n). Given the robot's
controlled coordinates (x, y, z, yaw for the 4-cable prototype), the remaining 6 - n pose
coordinates and the n tensions solve these 6 equations: damped Newton, vectorized over
samples, with continuation along a path for samples the default start does not reach.
Non-convergence and slack (negative) tensions are reported, never hidden.

Where that equilibrium needs a negative tension (a cable would have to push),
:func:`settle_slack` finds the pose the real robot takes: the winches pay out the lengths of the
commanded equilibrium, the pushing cable goes slack (zero tension, its straight line shorter
than its paid-out length) and the platform hangs on the others, in the equilibrium of
    sum_(i taut) tau_i w_i(zeta) + w_g(zeta) = 0,   l_i(zeta) = l_i(zeta*)  (i taut),
6 + k equations in the 6 pose coordinates and the k taut tensions (an active set: a taut cable
whose tension goes negative goes slack too; a slack cable whose line would exceed its length
is taut again).
The wrench matrix, gravity wrench and least-squares tensions are
:mod:`cablepose.models.statics`' (re-exported here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.kinematics import cable_kinematics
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
    "settle_slack",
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
    #: (N, n) True where a cable hangs slack (:func:`settle_slack`; None: not settled)
    slack_cables: np.ndarray | None = None
    #: (N, n) the cable lengths the winches paid out (eq. 3 at the commanded equilibrium; a slack
    #: cable's exceeds its straight line at the pose; None: not settled)
    paid_out_m: np.ndarray | None = None

    @property
    def slack(self) -> np.ndarray:
        """Samples with a slack cable: after :func:`settle_slack`, a cable hanging slack; before,
        a negative tension (a cable cannot push)."""
        if self.slack_cables is not None:
            return self.slack_cables.any(axis=1)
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


def _lengths(robot: Robot, q: np.ndarray) -> np.ndarray:
    R, p = _rp(q)
    return cable_kinematics(robot, R, p, jacobians=False).length_m


def _hang(robot, q, tau, taut, paid, scale, tol, max_iter, fd_step=1e-7):
    """Newton on the equilibrium of the cables ``taut`` (bool (n,)) at their paid-out lengths
    ``paid`` (N, n): unknowns the 6 pose coordinates and the taut tensions. Returns (q, tau,
    converged)."""
    ti = np.flatnonzero(taut)
    k = ti.size
    N = q.shape[0]

    def F(qq, tt, pl):
        R, p = _rp(qq)
        W, valid = wrench_matrix(robot, R, p)
        eq = np.einsum("nij,nj->ni", W[:, :, ti], tt) + gravity_wrench(robot, R)
        dl = _lengths(robot, qq)[:, ti] - pl
        return np.concatenate([eq, scale * dl], axis=1), valid

    q, t, paid = q.copy(), tau[:, ti].copy(), paid[:, ti]
    f, valid = F(q, t, paid)
    norm = np.linalg.norm(f, axis=1)
    for _ in range(max_iter):
        act = np.flatnonzero(valid & np.isfinite(norm) & (norm > tol))
        if act.size == 0:
            break
        qa, ta, fa, pa = q[act], t[act], f[act], paid[act]
        J = np.empty((act.size, 6 + k, 6 + k))
        for j in range(6):
            qp = qa.copy()
            qp[:, j] += fd_step
            J[:, :, j] = (F(qp, ta, pa)[0] - fa) / fd_step
        for j in range(k):
            tp = ta.copy()
            tp[:, j] += 1.0
            J[:, :, 6 + j] = F(qa, tp, pa)[0] - fa  # linear in the tensions
        try:
            du = np.linalg.solve(J, -fa[..., None])[..., 0]
        except np.linalg.LinAlgError:
            du = np.stack([np.linalg.lstsq(Ji, -fi, rcond=None)[0] for Ji, fi in zip(J, fa)])
        alpha = np.minimum(1.0, 0.05 / np.maximum(np.abs(du[:, 3:6]).max(axis=1), 1e-300))
        pending = np.arange(act.size)
        for _half in range(12):  # backtracking until ||F|| decreases
            if pending.size == 0:
                break
            cq = qa[pending] + alpha[pending, None] * du[pending, :6]
            ct = ta[pending] + alpha[pending, None] * du[pending, 6:]
            cf, cv = F(cq, ct, pa[pending])
            cn = np.linalg.norm(cf, axis=1)
            ok = (cv & (cn < (1 - 1e-4 * alpha[pending]) * norm[act[pending]])) | (_half == 11)
            rows = act[pending[ok]]
            q[rows], t[rows], f[rows], valid[rows], norm[rows] = cq[ok], ct[ok], cf[ok], cv[ok], cn[ok]
            pending = pending[~ok]
            alpha[pending] *= 0.5
    out = np.zeros((N, tau.shape[1]))
    out[:, ti] = t
    return q, out, valid & (norm <= tol)


def settle_slack(robot: Robot, result: StaticsResult, *, tol: float = 1e-9, max_iterations: int = 30,
                 max_rounds: int | None = None) -> StaticsResult:
    """The poses the robot holds when the winches pay out the lengths of ``result``'s
    equilibria (``solve_statics``) and a cable that would have to push goes slack (module
    docstring). Samples without a negative tension are returned unchanged. The result's tensions
    are >= 0 (a slack cable's exactly 0), its poses equilibria of the taut cables at their
    paid-out lengths (``residual``: the norm of the equilibrium and of the length equations,
    N and N per m g of length), ``slack_cables`` marks the slack cables and ``paid_out_m`` holds
    every cable's paid-out length. A sample whose active set does not settle within
    ``max_rounds`` (default n) or whose Newton does not converge is not converged."""
    q0 = np.array(result.xyz_rpy, dtype=float)
    tau = np.array(result.tensions_n, dtype=float)
    N, n = tau.shape
    base = result.converged & result.valid_geometry
    paid = np.full((N, n), np.nan)
    if base.any():
        paid[base] = _lengths(robot, q0[base])
    slack = np.zeros((N, n), dtype=bool)
    slack[base] = tau[base] < 0
    q, conv, resid, iters = q0.copy(), result.converged.copy(), np.array(result.residual, float), result.iterations
    todo = np.flatnonzero(slack.any(axis=1))
    scale = robot.mass_kg * float(np.linalg.norm(GRAVITY_MPS2))  # N per m of length
    rounds = n if max_rounds is None else int(max_rounds)
    for _round in range(rounds + 1):
        if todo.size == 0:
            break
        patterns, which = np.unique(slack[todo], axis=0, return_inverse=True)
        which = np.asarray(which).reshape(-1)
        again = []
        for g, pat in enumerate(patterns):
            rows = todo[which == g]
            taut = ~pat
            if not taut.any():  # nothing holds the platform
                conv[rows] = False
                continue
            qs, ts, ok = _hang(robot, q0[rows], np.where(slack[rows], 0.0, tau[rows]), taut, paid[rows], scale,
                               tol, max_iterations)
            q[rows], tau[rows], conv[rows] = qs, ts, ok
            # active set: a taut cable pushing goes slack; a slack cable whose line would be
            # longer than its paid-out length is taut
            line = _lengths(robot, qs)
            push = taut[None, :] & (ts < -tol)
            stretched = pat[None, :] & (line > paid[rows] + 1e-12)
            change = ok & (push | stretched).any(axis=1)
            slack[rows[change]] = (slack[rows[change]] | push[change]) & ~stretched[change]
            again.append(rows[change])
        todo = np.concatenate(again) if again else np.array([], dtype=int)
    conv[todo] = False  # the active set did not settle
    settled = np.flatnonzero(slack.any(axis=1) & conv)
    if settled.size:
        R, p = _rp(q[settled])
        W, _ = wrench_matrix(robot, R, p)
        eq = np.einsum("nij,nj->ni", W, tau[settled]) + gravity_wrench(robot, R)
        taut = ~slack[settled]
        dl = np.where(taut, _lengths(robot, q[settled]) - paid[settled], 0.0)
        resid = resid.copy()
        resid[settled] = np.linalg.norm(np.concatenate([eq, scale * dl], axis=1), axis=1)
    tau[slack] = 0.0
    return StaticsResult(q, tau, resid, conv, iters, result.valid_geometry, slack_cables=slack, paid_out_m=paid)
