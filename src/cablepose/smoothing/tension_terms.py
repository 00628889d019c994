"""The measured tensions' wrench balance on every pose of the smoother (issue 21, ``--tensions``).

:class:`TensionTerms` evaluates :func:`cablepose.models.tension_balance.tension_balance` on all
poses at once (vectorized numpy) and adds its Gauss-Newton blocks to the pose block of each
state of the compiled chain system (unary terms, as :class:`cablepose.smoothing.physics.StaticsTerms`);
:meth:`TensionTerms.factors` gives the same terms as GTSAM
:class:`cablepose.factors.tension_factors.TensionFactor` objects for the GTSAM path.

The whitening L^-1 (the tensions' std through the wrench matrix, and the model errors) is
evaluated at the first linearization of a solve and held through it (costs comparable within a
solve). Each pose's 6 unit-noise rows are under a Cauchy loss on their squared norm d^2,
rho = c^2 / 2 log(1 + d^2 / c^2) with c^2 the 99.9% chi-square quantile for 6 dof (22.46;
IRLS weight 1 / (1 + d^2 / c^2)): a pose the tensions cannot balance (a moving platform, a bad
load cell) loses their pull instead of being dragged, and one beyond c^2 at the solution is
flagged ``tensions_conflict``. A hard gate at the smoother's solution without the physics was
measured first and rejected: on the quasi-static realistic log it took out 62% of the poses,
the ones whose tilt the AHRS bias had moved, where the tensions help most.
"""

from __future__ import annotations

import gtsam
import numpy as np

from cablepose.factors.tension_factors import TensionFactor
from cablepose.models.robot import Robot
from cablepose.models.tension_balance import inertial_wrench_cov, tension_balance
from cablepose.smoothing.motion import pose_key
from cablepose.solvers.dk import TENSION_GATE

__all__ = ["TensionTerms"]


class TensionTerms:
    """The wrench-balance rows of the N poses with measured tensions ``tensions_n`` (N, n) N (NaN:
    no term on that row) and their std ``tension_std_n`` (n,) N."""

    def __init__(self, robot: Robot, tensions_n, tension_std_n):
        self.robot = robot
        self.tau = np.asarray(tensions_n, dtype=float)
        self.std = np.asarray(tension_std_n, dtype=float)
        self.N = self.tau.shape[0]
        #: rows with a term: every tension finite
        self.active = np.isfinite(self.tau).all(axis=1)
        #: rows beyond the Cauchy scale at the last evaluation (the flag ``tensions_conflict``)
        self.conflict = np.zeros(self.N, dtype=bool)
        self.whitening = None
        #: (N, 6, 6) the left-out Newton-Euler wrench as model error (:meth:`set_motion`; None: 0)
        self.motion_cov = None
        self.invalid = 0
        self.penalty = True  # the PhysicsTerms interface (no one-sided rows here)

    def __len__(self) -> int:
        return int(self.active.sum())

    def describe(self) -> str:
        return f"tension factor on {len(self)} pose(s)"

    def refresh(self) -> None:
        self.whitening = None

    def hold(self, R, p, W) -> None:
        pass

    def set_motion(self, t, values) -> None:
        """The model error of the quasi-static balance from the twists of ``values`` (a
        ChainValues with WNOA twists: the smoother's solution without the physics)."""
        W = getattr(values, "W", None)
        if W is not None and np.ndim(W) == 2 and W.shape[1] == 6:
            self.motion_cov = inertial_wrench_cov(self.robot, t, W)
            self.whitening = None

    def _residual(self, values, jacobians: bool):
        res = tension_balance(self.robot, values.R, values.p, self.tau, self.std, jacobians=jacobians,
                              whitening=self.whitening, extra_cov=self.motion_cov)
        if self.whitening is None and jacobians:
            self.whitening = res.whitening
        return res

    def _loss(self, res):
        """(rows used, residuals (N, 6) with unused rows 0, d^2 (N,), cost) at a model result."""
        ok = res.valid & self.active
        r = np.where(ok[:, None], res.residual, 0.0)
        d2 = np.sum(r * r, axis=1)
        self.conflict = ok & (d2 > TENSION_GATE)
        return ok, r, d2, 0.5 * TENSION_GATE * float(np.sum(np.log1p(d2 / TENSION_GATE)))

    def cost(self, values) -> float:
        return self._loss(self._residual(values, False))[3]

    def add_to_chain(self, values, D: np.ndarray, U: np.ndarray, g: np.ndarray) -> float:
        """w J^T J into each state's pose block, -w J^T r into its gradient (IRLS weight w of the
        Cauchy loss); returns the cost."""
        res = self._residual(values, True)
        ok, r, d2, cost = self._loss(res)
        self.invalid = int((self.active & ~res.valid).sum())
        w = 1.0 / (1.0 + d2 / TENSION_GATE)
        J = np.where(ok[:, None, None], res.jacobian, 0.0)
        D[:, :6, :6] += np.einsum("n,nri,nrj->nij", w, J, J)
        g[:, :6] -= np.einsum("n,nri,nr->ni", w, J, r)
        return cost

    def factors(self, held: bool = False) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        for k in np.flatnonzero(self.active):
            wh = None if not held or self.whitening is None else self.whitening[k]
            g.add(TensionFactor(pose_key(int(k)), self.robot, self.tau[k], self.std, whitening=wh,
                                cauchy_k=float(np.sqrt(TENSION_GATE))))
        return g
