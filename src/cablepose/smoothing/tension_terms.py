"""The measured tensions' wrench balance on every pose of the smoother (issue 21, ``--tensions``).

:class:`TensionTerms` evaluates :func:`cablepose.models.tension_balance.tension_balance` on all
poses at once (vectorized numpy) and adds its Gauss-Newton blocks to the pose block of each
state of the compiled chain system (unary terms, as :class:`cablepose.smoothing.physics.StaticsTerms`);
:meth:`TensionTerms.factors` gives the same terms as GTSAM
:class:`cablepose.factors.tension_factors.TensionFactor` objects for the GTSAM path.

The whitening L^-1 (the tensions' std through the wrench matrix, and the model errors) is
evaluated at the first linearization of a solve and held through it (costs comparable within a
solve). Rows are gated once, at the smoother's solution without the physics (:meth:`gate`): a
row whose 6 unit-noise rows have a chi-square beyond the 1 - 1e-3 quantile (a moving platform, a
bad load cell) gets no term and the flag ``tensions_conflict``.
"""

from __future__ import annotations

import gtsam
import numpy as np

from cablepose.factors.tension_factors import TensionFactor
from cablepose.models.robot import Robot
from cablepose.models.tension_balance import tension_balance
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
        #: rows with a term: every tension finite and, after :meth:`gate`, within the gate
        self.active = np.isfinite(self.tau).all(axis=1)
        #: rows the gate took out (the flag ``tensions_conflict``)
        self.conflict = np.zeros(self.N, dtype=bool)
        self.whitening = None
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

    def gate(self, values) -> None:
        """Take out the rows whose chi-square at ``values`` (a ChainValues) is beyond the gate."""
        res = tension_balance(self.robot, values.R, values.p, self.tau, self.std, jacobians=False)
        d2 = np.sum(res.residual ** 2, axis=1)
        ok = res.valid & (d2 <= TENSION_GATE)
        self.conflict = self.active & ~ok
        self.active = self.active & ok
        self.whitening = None

    def _residual(self, values, jacobians: bool):
        res = tension_balance(self.robot, values.R, values.p, self.tau, self.std, jacobians=jacobians,
                              whitening=self.whitening)
        if self.whitening is None and jacobians:
            self.whitening = res.whitening
        return res

    def cost(self, values) -> float:
        res = self._residual(values, False)
        r = np.where((res.valid & self.active)[:, None], res.residual, 0.0)
        return 0.5 * float(np.sum(r * r))

    def add_to_chain(self, values, D: np.ndarray, U: np.ndarray, g: np.ndarray) -> float:
        """J^T J into each state's pose block, -J^T r into its gradient; returns the cost."""
        res = self._residual(values, True)
        ok = res.valid & self.active
        self.invalid = int((self.active & ~res.valid).sum())
        r = np.where(ok[:, None], res.residual, 0.0)
        J = np.where(ok[:, None, None], res.jacobian, 0.0)
        D[:, :6, :6] += np.einsum("nri,nrj->nij", J, J)
        g[:, :6] -= np.einsum("nri,nr->ni", J, r)
        return 0.5 * float(np.sum(r * r))

    def factors(self, held: bool = False) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        for k in np.flatnonzero(self.active):
            wh = None if not held or self.whitening is None else self.whitening[k]
            g.add(TensionFactor(pose_key(int(k)), self.robot, self.tau[k], self.std, whitening=wh))
        return g
