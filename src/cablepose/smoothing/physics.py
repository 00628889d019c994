"""The physics factors of a trajectory for the smoothers (issue 21): Newton-Euler between every
pair of consecutive WNOA states (``--dynamics``).

:class:`DynamicsTerms` evaluates :func:`cablepose.models.dynamics.dynamics_residual` on all
N - 1 intervals at once (vectorized numpy) and adds its Gauss-Newton blocks to the compiled
chain system of :class:`cablepose.smoothing.chain.ChainProblem` (each interval couples states k
and k+1 only: two diagonal blocks and one upper block, so the system stays block
tridiagonal). :meth:`DynamicsTerms.factors` gives the same terms as GTSAM
:class:`cablepose.factors.physics_factors.DynamicsFactor`\\ s for the GTSAM path (and for a
user's own graph through ``extra_factors``, :mod:`cablepose.smoothing.user_factors`), which costs
a Python callback per interval and iteration (``experiments/physics_factors.py --dynamics-speed``).

An interval whose model is invalid at the current states (cable geometry) contributes nothing
at that iteration.
"""

from __future__ import annotations

import gtsam
import numpy as np

from cablepose.factors.physics_factors import DynamicsFactor
from cablepose.models.dynamics import dynamics_residual, dynamics_rows
from cablepose.models.robot import Robot
from cablepose.smoothing.motion import pose_key, twist_key

__all__ = ["DynamicsTerms"]


class DynamicsTerms:
    """Newton-Euler terms of samples 0..N-1 taken at times ``t`` (WNOA states)."""

    def __init__(self, robot: Robot, t, min_dt_s: float = 1e-6):
        if robot.n_cables >= 6:
            raise ValueError(f"dynamics: a robot with {robot.n_cables} >= 6 cables balances any wrench")
        self.robot = robot
        t = np.asarray(t, dtype=float)
        self.N = t.size
        self.dt = np.maximum(np.diff(t), min_dt_s)
        self.rows = dynamics_rows(robot)
        #: intervals left out (their model invalid) at the last evaluation
        self.invalid = 0

    def __len__(self) -> int:
        return max(self.N - 1, 0)

    def describe(self) -> str:
        return f"dynamics factor on {len(self)} interval(s)"

    def residual(self, R, p, W, jacobians: bool):
        return dynamics_residual(self.robot, R[:-1], p[:-1], W[:-1], R[1:], p[1:], W[1:], self.dt,
                                 jacobians=jacobians)

    def cost(self, values) -> float:
        """0.5 sum of the squared unit-noise rows at ``values`` (a ChainValues)."""
        if self.N < 2:
            return 0.0
        res = self.residual(values.R, values.p, values.W, False)
        r = np.where(res.valid[:, None], res.residual, 0.0)
        return 0.5 * float(np.sum(r * r))

    def add_to_chain(self, values, D: np.ndarray, U: np.ndarray, g: np.ndarray) -> float:
        """Add the Gauss-Newton blocks (J^T J into D and U, -J^T r into g; H delta = g) of every
        interval at ``values`` (a :class:`cablepose.smoothing.chain.ChainValues` with twists);
        returns their cost."""
        if self.N < 2:
            return 0.0
        res = self.residual(values.R, values.p, values.W, True)
        ok = res.valid
        self.invalid = int((~ok).sum())
        r = np.where(ok[:, None], res.residual, 0.0)
        Jp0, Jw0, Jp1, Jw1 = (np.where(ok[:, None, None], J, 0.0) for J in res.jacobians)
        A = np.concatenate([Jp0, Jw0], axis=2)  # (M, r, 12): state k
        B = np.concatenate([Jp1, Jw1], axis=2)  # state k+1
        D[:-1] += np.einsum("mri,mrj->mij", A, A)
        D[1:] += np.einsum("mri,mrj->mij", B, B)
        U += np.einsum("mri,mrj->mij", A, B)
        g[:-1] -= np.einsum("mri,mr->mi", A, r)
        g[1:] -= np.einsum("mri,mr->mi", B, r)
        return 0.5 * float(np.sum(r * r))

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """The same terms as GTSAM factors (one :class:`DynamicsFactor` per interval)."""
        g = gtsam.NonlinearFactorGraph()
        for k in range(len(self)):
            g.add(DynamicsFactor(pose_key(k), twist_key(k), pose_key(k + 1), twist_key(k + 1), float(self.dt[k]),
                                 self.robot))
        return g
