"""The smoother's Gauss-Newton system solved as a chain, in compiled code (no GTSAM elimination).

A smoother's linearized problem is block tridiagonal: state k (its pose, plus its body twist
with the WNOA prior) is tied by the motion prior to states k - 1 and k + 1 only, and every
measurement factor is unary (paper eqs. 6-12 per sample). GTSAM's sequential elimination of the
12-dimensional WNOA states dominated the smoother's time and memory (73,891 samples: 11 s of
47 s; 365,000 samples: about 6 GB). Here the same system is built and solved directly:

- the measurement factors are linearized by the compiled single-pose model of
  :mod:`cablepose.solvers.kernels` (the same as :func:`cablepose.models.measurements.predict`,
  tested equal), with the robust IRLS weights of
  :func:`cablepose.smoothing.graph.linearize_measurements`, and enter as A^T A and A^T b per sample;
- the motion prior and the weak pose priors are GTSAM's own factors re-implemented term for
  term in :mod:`cablepose.smoothing.chain_kernels` (``WnoaMotionFactorPose3``,
  ``BetweenFactorPose3``, ``PriorFactorPose3``) and tested equal to GTSAM's linearization;
- the normal equations H delta = g are solved by a block Cholesky factorization, and the
  marginal covariances come from the same factors by the backward recursion
  (:func:`cablepose.smoothing.chain_kernels.block_marginals`);
- states are numpy arrays (:class:`ChainValues`) retracted exactly as GTSAM retracts ``Pose3``
  (T Exp(xi)) and vectors;
- a few global variables shared by many states (the dynamics factor's centre-of-mass offset,
  ``ChainValues.c``) couple every state: their columns (:class:`GlobalBlocks`) are eliminated by
  a Schur complement (the banded chain solved for the right-hand side and each global column,
  then the small system), so the factorization stays block tridiagonal.

The GTSAM path (``implementation="gtsam"`` in :func:`cablepose.smoothing.smoother.smooth_trajectory`)
builds the same system as ``JacobianFactor``s and is the reference: tests hold the steps, the
costs and the marginals of the two equal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cablepose.models.robot import Robot
from cablepose.smoothing import chain_kernels as ck
from cablepose.smoothing.graph import LinearizedMeasurements
from cablepose.solvers.robust import LOSSES, RobustLoss, as_loss
from cablepose.solvers.kernels import available, geometry_cached
from cablepose.smoothing.motion import MotionPrior

__all__ = ["ChainValues", "ChainSystem", "ChainProblem", "GlobalBlocks", "MIN_PIVOT", "measurement_information"]

#: A Cholesky pivot below this fraction of its diagonal entry (in H, before elimination) means
#: the linear system is indeterminate (a direction no factor constrains): the solve fails, as
#: GTSAM's does. Measured: a singular chain gives 2e-15; the smallest ratio of well-posed logs
#: (quasi-static, swing, driven; 100 Hz and 1 kHz; sli and li; realistic errors) was 7e-6 to 2e-8.
MIN_PIVOT = 1e-13


@dataclass(frozen=True, eq=False)
class ChainValues:
    """States of a chain: poses (R (N, 3, 3), p (N, 3)) and body twists W (N, 6) ((N, 0)
    without twists); ``c`` (G,): global variables shared by every state (the centre-of-mass
    offset of the dynamics factor; (0,) without)."""

    R: np.ndarray
    p: np.ndarray
    W: np.ndarray
    c: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def from_matrices(cls, world_T_platform: np.ndarray, twists: np.ndarray | None = None) -> "ChainValues":
        M = np.asarray(world_T_platform, dtype=float)
        N = M.shape[0]
        W = np.zeros((N, 0)) if twists is None else np.ascontiguousarray(twists, dtype=float)
        return cls(np.ascontiguousarray(M[:, :3, :3]), np.ascontiguousarray(M[:, :3, 3]), W)

    def matrices(self) -> np.ndarray:
        """(N, 4, 4) pose matrices."""
        N = self.R.shape[0]
        M = np.zeros((N, 4, 4))
        M[:, :3, :3] = self.R
        M[:, :3, 3] = self.p
        M[:, 3, 3] = 1.0
        return M

    def with_globals(self, c) -> "ChainValues":
        """The same states with the global variables ``c``."""
        return ChainValues(self.R, self.p, self.W, np.asarray(c, dtype=float).copy())

    def retract(self, delta: np.ndarray, alpha: float = 1.0) -> "ChainValues":
        """States moved by alpha * delta (N, s): T Exp(alpha xi) and twist + alpha dtwist; a
        delta of N + 1 rows carries the global variables' step in its last row's first G
        entries (:meth:`ChainProblem.solve`)."""
        N, G = self.R.shape[0], self.c.size
        W = self.W if self.W.shape[1] else np.zeros((N, 6))
        c = self.c
        if delta.shape[0] == N + 1:
            c = self.c + alpha * delta[N, :G]
            delta = delta[:N]
        R, p, W2 = ck.retract(self.R, self.p, W, np.ascontiguousarray(delta), float(alpha))
        return ChainValues(R, p, W2 if self.W.shape[1] else self.W, c)


@dataclass(eq=False)
class ChainSystem:
    """The block-tridiagonal Gauss-Newton system H delta = g: diagonal blocks D (N, s, s),
    upper blocks U (N-1, s, s), right-hand side g (N, s); ``cost`` the total error at the
    linearization point."""

    D: np.ndarray
    U: np.ndarray
    g: np.ndarray
    cost: float
    #: the global variables' blocks (None without)
    glob: "GlobalBlocks | None" = None

    def rhs(self) -> np.ndarray:
        """The right-hand side in the step's layout: g (N, s), and with global variables one more
        row holding theirs (padded with zeros)."""
        if self.glob is None:
            return self.g
        extra = np.zeros((1, self.g.shape[1]))
        extra[0, :self.glob.g.size] = self.glob.g
        return np.concatenate([self.g, extra])

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, g) as a dense matrix and vector (for tests on short chains)."""
        N, s = self.g.shape
        H = np.zeros((N * s, N * s))
        for k in range(N):
            H[k * s:(k + 1) * s, k * s:(k + 1) * s] = self.D[k]
            if k < N - 1:
                H[k * s:(k + 1) * s, (k + 1) * s:(k + 2) * s] = self.U[k]
                H[(k + 1) * s:(k + 2) * s, k * s:(k + 1) * s] = self.U[k].T
        return H, self.g.ravel()


@dataclass(eq=False)
class GlobalBlocks:
    """The global variables' part of the Gauss-Newton system: coupling blocks C (N, s, G) (H's
    columns of the G variables against each state), their own block H (G, G) and right-hand
    side g (G,)."""

    C: np.ndarray
    H: np.ndarray
    g: np.ndarray

    @classmethod
    def zeros(cls, N: int, s: int, G: int) -> "GlobalBlocks":
        return cls(np.zeros((N, s, G)), np.zeros((G, G)), np.zeros(G))


@dataclass(eq=False)
class ChainFactor:
    """Block Cholesky factors of a :class:`ChainSystem` (L_k in ``L``, M_k^T in ``Mt``)."""

    L: np.ndarray
    Mt: np.ndarray
    worst_pivot: float


class ChainProblem:
    """The smoother's problem as a chain (same interface as the GTSAM ``_Problem`` of
    :mod:`cablepose.smoothing.smoother`).

    ``q_int`` (N-1, 6): WNOA PSD per interval (WNOA prior); ``pose_priors``: (rows, poses
    (K, 4, 4), sigma) isotropic pose priors; ``twist_prior_sigma``: isotropic prior on the first
    twist (WNOA); ``motion_dof`` > 0: a Student-t loss with that many degrees of freedom on each
    WNOA factor (:func:`cablepose.smoothing.chain_kernels.wnoa_assemble_robust`), 0: Gaussian."""

    def __init__(self, robot: Robot, t: np.ndarray, Zg: np.ndarray, prior: MotionPrior, q_int, loss: RobustLoss,
                 pose_priors, twist_prior_sigma: float, min_pivot: float = MIN_PIVOT, motion_dof: float = 0.0,
                 extra=None, physics=None):
        if not available():
            raise ValueError("the chain solver needs numba (pip install 'numba>=0.59'); use implementation='gtsam'")
        self.robot, self.loss, self.min_pivot = robot, as_loss(loss), float(min_pivot)
        if not (np.isfinite(motion_dof) and motion_dof >= 0):
            raise ValueError(f"motion_dof: expected Student-t degrees of freedom > 0, or 0 (Gaussian), got {motion_dof}")
        self.motion_dof = float(motion_dof)  # Student-t loss on each WNOA factor (0: Gaussian)
        self.loss_code = LOSSES.index(self.loss.name)  # 0 none, 1 huber, 2 cauchy (as the kernel)
        self.is_angle = np.ascontiguousarray(robot.angle_channels, dtype=np.bool_)
        self.geometry = geometry_cached(robot)
        self.wnoa = prior.model == "wnoa"
        t = np.asarray(t, dtype=float)
        self.N = N = t.size
        self.s = 12 if self.wnoa else 6
        dt = np.maximum(np.diff(t), prior.min_dt_s)
        self.dt = np.ascontiguousarray(dt)
        if self.wnoa:
            Q = np.broadcast_to(np.asarray(prior.q if q_int is None else q_int, dtype=float), (max(N - 1, 0), 6))
            self.qinv = np.ascontiguousarray(1.0 / Q)
        else:
            sig = np.array([prior.between_sigmas(d) for d in dt]).reshape(-1, 6)
            self.info = np.ascontiguousarray(1.0 / sig**2)
        rows, M, sigma = pose_priors
        rows = np.asarray(rows, dtype=np.int64)
        M = np.asarray(M, dtype=float).reshape(-1, 4, 4)
        self.prior_rows = np.ascontiguousarray(rows)
        self.prior_R = np.ascontiguousarray(M[:, :3, :3])
        self.prior_p = np.ascontiguousarray(M[:, :3, 3])
        self.prior_info = np.full(rows.size, 1.0 / float(sigma) ** 2)
        self.twist_info = 1.0 / float(twist_prior_sigma) ** 2
        #: the user's factors (:class:`cablepose.smoothing.user_factors.UserFactors`, each on one
        #: state or two consecutive ones), linearized by GTSAM at every iteration
        self.extra = extra if extra is not None and len(extra) else None
        if self.extra is not None and not self.extra.chain:
            raise ValueError("ChainProblem: a user factor couples states that are not consecutive")
        #: vectorized physics terms between consecutive states (``cablepose.smoothing.physics``)
        self.physics = physics
        #: covariance of the global variables from the last solve that had them (G, G)
        self.global_covariance = None
        #: (N, m) multiplier of each reading's std (None: the robot file's std), e.g. the dynamics
        #: solve's low-tension swivels (the robot file's ``stiction_std_scale``)
        self.std_scale = None
        self.set_measurements(Zg)

    # --- the interface the smoother drives ---------------------------------------------------
    ordering = None

    def set_measurements(self, Zg) -> None:
        self.Zg = Zg
        self._last = None
        self.rows = np.flatnonzero(np.isfinite(Zg).any(axis=1)).astype(np.int64)
        self.Zrows = np.ascontiguousarray(Zg[self.rows], dtype=float)
        sig = np.broadcast_to(self.robot.channel_std, self.Zrows.shape)
        if self.std_scale is not None:
            sig = sig * self.std_scale[self.rows]
        self.sig = np.ascontiguousarray(sig, dtype=float)

    def poses(self, values: ChainValues) -> np.ndarray:
        return values.matrices()

    def twists(self, values: ChainValues) -> np.ndarray:
        return values.W

    def _measurements(self, values: ChainValues, D=None, g=None):
        """Run the compiled measurement kernel on the rows with data (adding to D, g when given)."""
        K, m = self.rows.size, self.Zrows.shape[1]
        u = np.empty((K, m))
        w = np.empty((K, m))
        valid = np.empty(K, dtype=bool)
        cost = np.empty(K)
        jac = D is not None
        if not jac:
            D, g = np.zeros((1, 1, 1)), np.zeros((1, 1))
        ck.measurement_assemble(values.R, values.p, self.rows, self.Zrows, self.sig, self.is_angle, self.loss_code,
                                self.loss.tuning, *self.geometry, D, g, jac, u, w, valid, cost)
        return u, w, valid, cost

    def linearize_meas(self, values: ChainValues, jacobians=False) -> LinearizedMeasurements:
        """The measurement factors at ``values`` as a :class:`LinearizedMeasurements` without the
        Jacobian blocks (A None): whitened residuals, weights, costs (for the gate and the report)."""
        u, w, valid, cost = self._meas_outputs(values)
        hit = self._last
        if hit is not None and hit[0] is values and hit[2] is self.Zg and hit[1] is not None:
            return hit[1]
        used = np.isfinite(u)
        uz = np.where(used, u, 0.0)
        sw = np.sqrt(w)
        lin = LinearizedMeasurements(self.rows, np.arange(self.Zrows.shape[1]), None, -sw * uz, sw / self.sig, u, w,
                                     used, valid, cost, np.where(used, u * self.sig, np.nan))
        self._last = (values, lin, self.Zg, (u, w, valid, cost))
        return lin

    def _meas_outputs(self, values: ChainValues):
        """(u, w, valid, cost) of the measurement kernel at ``values`` (cached for the last values:
        the cost of an accepted step is read again by the gate and the report)."""
        hit = self._last
        if hit is not None and hit[0] is values and hit[2] is self.Zg:
            return hit[3]
        out = self._measurements(values)
        self._last = (values, None, self.Zg, out)
        return out

    def _prior_terms(self, values: ChainValues, D, U, g, jac: bool) -> float:
        """Motion prior, pose priors and the first twist's prior; added to (D, U, g) with ``jac``
        (without, only the cost: D, U, g may be None)."""
        if not jac:
            D = U = np.zeros((1, 1, 1))
            g = np.zeros((1, 1))
        if self.wnoa:
            self.motion_d2 = np.empty(max(self.N - 1, 0))
            cost = ck.wnoa_assemble_robust(values.R, values.p, values.W, self.dt, self.qinv, self.motion_dof, D, U, g,
                                           jac, self.motion_d2)
            w0 = values.W[0]
            cost += 0.5 * self.twist_info * float(w0 @ w0)
            if jac:
                D[0, 6:, 6:] += self.twist_info * np.eye(6)
                g[0, 6:] -= self.twist_info * w0
        else:
            cost = ck.between_assemble(values.R, values.p, self.info, D, U, g, jac)
        if self.prior_rows.size:
            cost += ck.pose_prior_assemble(self.prior_rows, self.prior_R, self.prior_p, self.prior_info, values.R,
                                           values.p, D, g, jac)
        return float(cost)

    def linearize(self, values: ChainValues) -> ChainSystem:
        N, s = self.N, self.s
        D = np.zeros((N, s, s))
        U = np.zeros((max(N - 1, 0), s, s))
        g = np.zeros((N, s))
        cost = self._prior_terms(values, D, U, g, True)
        meas_cost = self._measurements(values, D, g)[3]
        if self.extra is not None:
            cost += self.extra.add_to_chain(self.extra.values_from_chain(values), D, U, g)
        glob = None
        if self.physics is not None:
            G = getattr(self.physics, "n_global", 0)
            if G:
                glob = GlobalBlocks.zeros(N, s, G)
                cost += self.physics.add_to_chain(values, D, U, g, glob)
            else:
                cost += self.physics.add_to_chain(values, D, U, g)
        return ChainSystem(D, U, g, cost + float(meas_cost.sum()), glob)

    def cost(self, values: ChainValues) -> float:
        c = self._prior_terms(values, None, None, None, False) + float(self._meas_outputs(values)[3].sum())
        if self.extra is not None:
            c += self.extra.error(self.extra.values_from_chain(values))
        if self.physics is not None:
            c += self.physics.cost(values)
        return c

    def factorize(self, system: ChainSystem, overwrite: bool = True) -> ChainFactor:
        """Block Cholesky of the system (in place with ``overwrite``). Raises ``RuntimeError``
        ("Indeterminate linear system ...", naming the sample) when a pivot falls below
        ``min_pivot`` of its diagonal entry, like GTSAM's elimination."""
        L = system.D if overwrite else system.D.copy()
        Mt = system.U if overwrite else system.U.copy()
        k, ratio = ck.block_cholesky(L, Mt, self.min_pivot)
        if k >= 0:
            raise RuntimeError(f"Indeterminate linear system: at sample {int(k)} (eliminated in time order, pivot "
                               f"ratio {ratio:.3g}): a direction of the states up to it is constrained by no factor")
        return ChainFactor(L, Mt, float(ratio))

    def solve(self, system: ChainSystem):
        """(delta (N, s), factor) of one Gauss-Newton step; ``system`` is consumed. With global
        variables (``system.glob``): the Schur complement of their G columns (H_gg - C^T H^-1 C)
        d_c = g_c - C^T H^-1 g, from one forward pass of the banded factors over [g, C], and the
        states' step H^-1 (g - C d_c) from one backward pass; delta then has N + 1 rows, the last
        one holding d_c (padded)."""
        g, glob = system.g, system.glob
        f = self.factorize(system, overwrite=True)
        if glob is None:
            return ck.block_solve(f.L, f.Mt, g), f
        N, s = g.shape
        G = glob.g.size
        # H = L L^T: with W = L^-1 C and w = L^-1 g (one forward pass over the factors for [g, C]),
        # the Schur complement is H_gg - W^T W, its right-hand side g_c - W^T w, and the states' step
        # L^-T (w - W d_c) (one backward pass)
        F = ck.block_forward_multi(f.L, f.Mt, np.ascontiguousarray(np.concatenate([g[:, :, None], glob.C], axis=2)))
        Wf = F[:, :, 1:].reshape(N * s, G)
        w = F[:, :, 0]
        Sg = glob.H - Wf.T @ Wf
        Sg = 0.5 * (Sg + Sg.T)
        try:
            Lg = np.linalg.cholesky(Sg)
        except np.linalg.LinAlgError:
            raise RuntimeError("Indeterminate linear system: the global variables (centre-of-mass offset) are "
                               "constrained by no factor") from None
        rhs = glob.g - Wf.T @ w.reshape(N * s)
        dc = np.linalg.solve(Lg.T, np.linalg.solve(Lg, rhs))
        self.global_covariance = np.linalg.inv(Sg)
        out = np.zeros((N + 1, s))
        out[:N] = ck.block_backward(f.L, f.Mt, np.ascontiguousarray(w - F[:, :, 1:] @ dc))
        out[N, :G] = dc
        return out, f

    def marginals(self, values: ChainValues, factor: ChainFactor | None = None) -> np.ndarray:
        """(N, s, s) marginal covariances (tangent [omega, v] of the pose, then the twist) from
        ``factor`` (the last Gauss-Newton step; consumed: its L holds the result afterwards) or
        from a new linearization at ``values``."""
        f = self.factorize(self.linearize(values)) if factor is None else factor
        # in place: the marginals replace L (no second (N, s, s) array); the factor is consumed
        S = f.L
        ck.block_marginals_into(S, f.Mt, S)
        f.L = f.Mt = None
        return S


def measurement_information(robot: Robot, world_T_platform: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's own measurement information J^T Q^-1 J (N, 6, 6) at its pose (eq. 12's inverse
    covariance; Q the robot file's sigmas; zeros where the row has no reading) and whether the
    model is valid on every reading of the row (N,). Compiled kernel when numba is available,
    else :func:`cablepose.smoothing.graph.linearize_measurements`."""
    M = np.asarray(world_T_platform, dtype=float).reshape(-1, 4, 4)
    Z = np.asarray(Z, dtype=float)
    N, m = Z.shape
    rows = np.flatnonzero(np.isfinite(Z).any(axis=1)).astype(np.int64)
    info = np.zeros((N, 6, 6))
    valid = np.ones(N, dtype=bool)
    if rows.size == 0:
        return info, valid
    if available():
        Zr = np.ascontiguousarray(Z[rows])
        sig = np.ascontiguousarray(np.broadcast_to(robot.channel_std, Zr.shape), dtype=float)
        u, w = np.empty(Zr.shape), np.empty(Zr.shape)
        ok, cost = np.empty(rows.size, dtype=bool), np.empty(rows.size)
        g = np.zeros((N, 6))
        ck.measurement_assemble(np.ascontiguousarray(M[:, :3, :3]), np.ascontiguousarray(M[:, :3, 3]), rows, Zr, sig,
                                np.ascontiguousarray(robot.angle_channels, dtype=np.bool_), 0, 1.0,
                                *geometry_cached(robot), info, g, True, u, w, ok, cost)
        valid[rows] = ok
        return info, valid
    from cablepose.smoothing.graph import linearize_measurements

    lin = linearize_measurements(robot, M[rows], Z[rows], loss="none")
    info[rows] = np.einsum("kci,kcj->kij", lin.A, lin.A)
    valid[rows] = lin.valid
    return info, valid
