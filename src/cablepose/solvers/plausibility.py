"""Physical plausibility of estimated poses (vectorized over samples).

A direct-kinematics solution can fit the measurements and still be physically impossible: with
as many residuals as unknowns the cable lengths and two inclinometer angles are matched equally
well by the *mirror* branch, the platform reflected above the pulleys (z > 1.839 m on the
prototype), where every cable would have to push. A pose is plausible when all three hold:

1. **Cable side** (physical side of each pulley or anchor). Suspended robots: every attachment
   point a_i lies below its cable's exit point b_i on the pulley (eq. 3's b_i), by
   ``exit_clearance_m`` (gravity is what keeps them taut: a suspended-only rule). Any other
   robot (``configuration = "fully_constrained"``): every cable leaves its exit point towards
   the workspace, (a_i - b_i) . (c - d_i) > ``exit_clearance_m`` |c - d_i| with c the
   workspace box's centre (a cable cannot reach through the frame to the far side).
2. **Workspace box**: the platform origin lies inside the box the robot file declares
   (``[workspace] box_min_m / box_max_m``) or, by default, :func:`default_workspace_box`: for
   a suspended robot the pulleys' bounding box in x and y, and in z from (the largest
   horizontal span + 0.5 m) below the lowest pulley up to the lowest pulley (x +-1.068, y
   +-1.155, z -0.971..1.839 m on the prototype, which declares this box in its file); for a
   fully constrained robot the exit points' bounding box.
3. **Statics** (optional, ``PlausibilityCheck(statics=True)``, off by default): the least-squares
   tensions of the wrench matrix at the pose (as :func:`cablepose.sim.statics.tensions_at`) must
   all be >= ``-tension_tol_n`` (default 10 % of the platform weight). Off by default because it
   is not discriminating enough: on the 365,000-sample ``realistic`` log (sensors li), DK poses
   within 5 cm of the truth need least-squares tensions down to -224 N (0.9 % of them below
   -12.7 N: with 4 cables and 6 equations the tensions swing wildly for poses a few mm or a
   fraction of a degree off equilibrium), while the mirror poses were all caught by checks 1
   and 2. With more than 6 cables the least-squares tensions are not the test (internal forces
   are free): the pose is refused when no distribution with every tension >= 0 balances the
   weight (:func:`cablepose.models.tensions.distribute_tensions`). Logged tensions
   (``tau1..n``) are not used: on a moving platform they balance gravity
   *and* inertia, so an equilibrium test against them rejects good poses of fast motion.

Codes are bit flags, so a row can fail several checks; :func:`describe` turns them into text.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.kinematics import cable_kinematics
from cablepose.models.robot import Robot
from cablepose.models.tensions import GRAVITY_MPS2, distribute_tensions
from cablepose.models.rotations import rotation_from_rpy

__all__ = [
    "PLAUSIBLE",
    "CABLE_ABOVE_EXIT",
    "OUTSIDE_WORKSPACE",
    "NEGATIVE_TENSION",
    "INVALID",
    "PlausibilityCheck",
    "default_workspace_box",
    "workspace_box",
    "plausibility_codes",
    "describe",
]

PLAUSIBLE = 0
CABLE_ABOVE_EXIT = 1  # an attachment point is not below its pulley exit (mirror branch)
OUTSIDE_WORKSPACE = 2  # the platform origin is outside the workspace box
NEGATIVE_TENSION = 4  # the statics need a cable to push
INVALID = 8  # non-finite pose or the cable model is invalid there

_TEXT = {
    CABLE_ABOVE_EXIT: "attachment point on the wrong side of its cable's exit point (above it on a suspended "
                      "robot: mirror branch)",
    OUTSIDE_WORKSPACE: "platform outside the workspace box",
    NEGATIVE_TENSION: "statics need a negative cable tension",
    INVALID: "pose invalid for the cable model",
}

#: Default depth of the workspace box below the lowest pulley, as a multiple of the pulleys'
#: largest horizontal span (plus 0.5 m): generous, it only rejects absurd poses.
DEFAULT_DEPTH_SPANS = 1.0


@dataclass(frozen=True)
class PlausibilityCheck:
    """Settings of the plausibility test (SI units)."""

    exit_clearance_m: float = 0.0  # a_i,z must be < b_i,z - clearance
    tension_tol_n: float | None = None  # None: 10 % of the platform weight
    statics: bool = False  # apply the statics check (see the module docstring)
    box: np.ndarray | None = None  # (2, 3) [min; max] of the platform origin; None: the robot's

    def tolerance_n(self, robot: Robot) -> float:
        return 0.1 * robot.mass_kg * 9.81 if self.tension_tol_n is None else float(self.tension_tol_n)


def default_workspace_box(robot: Robot) -> np.ndarray:
    """(2, 3) [min; max]: the pulleys' entry points' bounding box in x and y; in z from
    (largest horizontal span + 0.5 m) below the lowest entry point up to the lowest entry point
    (suspended robots); the entry points' bounding box (fully constrained robots)."""
    D = np.asarray(robot.entry_points_m)
    lo, hi = D.min(axis=0), D.max(axis=0)
    if not robot.suspended:
        return np.stack([lo, hi])
    span = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    z_top = float(lo[2])
    return np.array([[lo[0], lo[1], z_top - DEFAULT_DEPTH_SPANS * span - 0.5], [hi[0], hi[1], z_top]])


def workspace_box(robot: Robot) -> np.ndarray:
    """The robot file's workspace box (``[workspace]``) or :func:`default_workspace_box`."""
    box = getattr(robot, "workspace_box_m", None)
    return default_workspace_box(robot) if box is None else np.asarray(box, dtype=float)


def _least_squares_tensions(robot: Robot, R: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares tensions (N, n) from the wrench matrix [t_i; (R a'_i) x t_i] (see
    :mod:`cablepose.sim.statics`), given attachment a_i and exit b_i points (N, n, 3)."""
    v = b - a
    t = v / np.linalg.norm(v, axis=-1, keepdims=True)
    Ra = np.einsum("nij,cj->nci", R, robot.attachments_m)
    W = np.concatenate([t, np.cross(Ra, t)], axis=-1).transpose(0, 2, 1)  # (N, 6, n)
    mg = robot.mass_kg * GRAVITY_MPS2
    rG = R @ robot.center_of_mass_m
    wg = np.concatenate([np.broadcast_to(mg, rG.shape), np.cross(rG, mg)], axis=-1)
    if robot.n_cables > 6:  # internal forces are free: is there a distribution that never pushes?
        tau, feasible = distribute_tensions(W, -wg, 0.0, max(robot.tension_max_n, robot.mass_kg * 9.81))
        return np.where(feasible[:, None], tau, -np.inf)
    WtW = W.transpose(0, 2, 1) @ W
    rhs = -np.einsum("nji,nj->ni", W, wg)
    good = np.isfinite(WtW).all(axis=(1, 2)) & (np.abs(np.linalg.det(WtW)) > 1e-12)
    tau = np.full(rhs.shape, np.nan)
    if good.any():
        tau[good] = np.linalg.solve(WtW[good], rhs[good][..., None])[..., 0]
    return tau


def plausibility_codes(
    robot: Robot,
    xyz_rpy=None,
    *,
    world_R_platform=None,
    world_p_platform=None,
    check: PlausibilityCheck | None = None,
    kernel: str | None = None,
) -> np.ndarray:
    """Plausibility bit codes (N,) int of N poses (0 = plausible).

    Poses as ``xyz_rpy`` (N, 6) or as rotations (N, 3, 3) and positions (N, 3). Rows whose pose
    is NaN get code 0 (nothing to judge).

    ``kernel``: ``"numba"`` (:func:`cablepose.solvers.leverage.plausibility_rows`, one compiled
    pass; ``xyz_rpy`` poses without the statics check only, else the numpy code runs),
    ``"numpy"`` (the reference) or None: numba when importable.
    """
    check = check or PlausibilityCheck()
    if xyz_rpy is not None and not check.statics and kernel != "numpy" and robot.suspended:
        from cablepose.solvers.kernels import resolve

        if resolve(kernel) == "numba":
            from cablepose.solvers.leverage import plausibility_rows

            box = check.box if check.box is not None else workspace_box(robot)
            return plausibility_rows(robot, np.asarray(xyz_rpy, dtype=float), box, check.exit_clearance_m)
    if xyz_rpy is not None:
        X = np.atleast_2d(np.asarray(xyz_rpy, dtype=float))
        R, p = rotation_from_rpy(X[:, 3:]), X[:, :3]
    else:
        R = np.asarray(world_R_platform, dtype=float).reshape(-1, 3, 3)
        p = np.asarray(world_p_platform, dtype=float).reshape(-1, 3)
    N = p.shape[0]
    code = np.zeros(N, dtype=np.int64)
    have = np.isfinite(p).all(axis=1) & np.isfinite(R).all(axis=(1, 2))
    if not have.any():
        return code
    idx = np.flatnonzero(have)
    Rh, ph = R[idx], p[idx]
    kin = cable_kinematics(robot, Rh, ph, jacobians=False)
    a, b = kin.attachment_m, kin.exit_point_m
    valid = kin.valid.all(axis=1)
    c = np.where(valid, 0, INVALID)
    box = check.box if check.box is not None else workspace_box(robot)
    with np.errstate(invalid="ignore"):
        if robot.suspended:
            above = (a[..., 2] >= b[..., 2] - check.exit_clearance_m).any(axis=1)
        else:
            inward = box.mean(axis=0) - np.asarray(robot.entry_points_m)  # (n, 3)
            reach = np.einsum("ncj,cj->nc", a - b, inward)
            above = (reach <= check.exit_clearance_m * np.linalg.norm(inward, axis=1)).any(axis=1)
    c |= np.where(valid & above, CABLE_ABOVE_EXIT, 0)
    outside = ((ph < box[0]) | (ph > box[1])).any(axis=1)
    c |= np.where(outside, OUTSIDE_WORKSPACE, 0)
    if check.statics:
        tau = np.full((idx.size, robot.n_cables), np.nan)
        if valid.any():
            tau[valid] = _least_squares_tensions(robot, Rh[valid], a[valid], b[valid])
        with np.errstate(invalid="ignore"):
            neg = (tau < -check.tolerance_n(robot)).any(axis=1)
        c |= np.where(valid & neg, NEGATIVE_TENSION, 0)
    code[idx] = c
    return code


def describe(code: int) -> str:
    """Human-readable reasons of one plausibility code ("" when plausible)."""
    return "; ".join(text for bit, text in _TEXT.items() if int(code) & bit)
