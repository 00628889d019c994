"""The sliding window's GTSAM engine: the window's problem as GTSAM factors, linearized and
eliminated by GTSAM, on the fixed-lag schedule of :class:`cablepose.smoothing.window_chain.FixedLagSchedule`.

The compiled engine (:class:`cablepose.smoothing.window_chain.ChainFixedLag`) and this one run
the same fixed-lag smoother: the same states, the same linearization point per state, the same
relinearization rule and cycles per update, the same marginalization time. What differs is who
computes the numbers. Here every factor is a GTSAM object linearized by GTSAM at the
linearization points (``NonlinearFactor.linearize``):

- per state: its measurements (the shared vectorized model,
  :func:`cablepose.smoothing.graph.linearize_measurements`, eq. 6, as one whitened
  ``JacobianFactor``), the zero-twist ``PriorFactorVector`` of a ``prior_only`` state, the user's
  factors on that state;
- per interval: GTSAM's ``WnoaMotionFactorPose3`` (or ``BetweenFactorPose3``, random walk) and
  the user's factors on the two states;
- the marginal of the states that left: GTSAM's partial elimination
  (``GaussianFactorGraph.eliminatePartialSequential``) of the factors touching them, kept as
  ``LinearContainerFactor`` s at the linearization points, as GTSAM's fixed-lag smoothers keep
  theirs; the first state's weak priors the same way;
- the user's factors on states further apart (only this engine takes them).

Each solve eliminates the window's ``GaussianFactorGraph`` in chain order
(``eliminateSequential``); the steps go through the same wildfire rule as the compiled
back-substitution, so relinearization decisions are the same. Marginal covariances:
``gtsam.Marginals`` of the last linearization. No numba is needed.
"""

from __future__ import annotations

import gtsam
import numpy as np

from cablepose.models.robot import Robot
from cablepose.smoothing.chain import MIN_PIVOT
from cablepose.smoothing.graph import RobustLoss, linearize_measurements, unit_noise
from cablepose.smoothing.motion import pose_key, twist_key
from cablepose.smoothing.window_chain import FixedLagSchedule

__all__ = ["GtsamFixedLag"]


def _colsq(f: gtsam.GaussianFactor) -> dict:
    """{key: (6,) the squared column norms of the factor's whitened Jacobian}: its share of the
    diagonal of the information matrix (the pivot test's scale)."""
    A, _b = f.jacobian()
    A = np.asarray(A, dtype=float)
    return {int(k): (A[:, 6 * i:6 * i + 6] ** 2).sum(axis=0) for i, k in enumerate(f.keys())}


class GtsamFixedLag(FixedLagSchedule):
    """The window's fixed-lag smoother on GTSAM (module docstring). ``robot`` and ``loss``: the
    measurement model; the other options as :class:`FixedLagSchedule`."""

    def __init__(self, lag_s: float, wnoa: bool, robot: Robot, loss: RobustLoss, *, relinearize_tol: float = 1e-3,
                 max_iterations: int = 2, min_pivot: float = MIN_PIVOT, wildfire: float = 1e-4, capacity: int = 256,
                 motion_gate_d2: float | None = None):
        super().__init__(lag_s, wnoa, robot.n_channels, relinearize_tol=relinearize_tol,
                         max_iterations=max_iterations, min_pivot=min_pivot, wildfire=wildfire, capacity=capacity,
                         motion_gate_d2=motion_gate_d2)
        self.robot, self.loss = robot, loss
        self._state_f: dict = {}  # sample key -> [GaussianFactor] of that state at its linearization point
        self._interval_f: dict = {}  # sample key k -> [GaussianFactor] of the interval (k-1, k)
        self._prior_f: list = []  # [LinearContainerFactor]: the marginal of the states that left
        self._general: dict = {}  # index of a user factor on distant states -> "active" / "skipped" / "used"
        self._exact = None  # (n, s) the exact steps of the last solve
        self._gfg = None  # the last solve's linear system
        self._solution = None

    # -- values ------------------------------------------------------------------------------
    def _keys(self, key: int) -> list:
        return [pose_key(key), twist_key(key)] if self.wnoa else [pose_key(key)]

    def _values(self, rows, estimates: bool = False) -> gtsam.Values:
        """Values of the linearization points (or the estimates) of ``rows``."""
        rows = np.asarray(list(rows), dtype=np.int64)
        if estimates:
            R, p, W = self.estimates(rows)
        else:
            R, p, W = self.Rl[rows], self.pl[rows], self.Wl[rows]
        vals = gtsam.Values()
        for j, i in enumerate(rows):
            key = self.key_of(int(i))
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = R[j], p[j]
            vals.insert(pose_key(key), gtsam.Pose3(M))
            if self.wnoa:
                vals.insert(twist_key(key), np.array(W[j], dtype=float))
        return vals

    def _retract(self, rows: np.ndarray):
        K = rows.size
        R, p, W = np.empty((K, 3, 3)), np.empty((K, 3)), np.array(self.Wl[rows], dtype=float)
        for j, i in enumerate(rows):
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = self.Rl[i], self.pl[i]
            T = gtsam.Pose3(M).retract(np.array(self.delta[i, :6], dtype=float))
            R[j], p[j] = T.rotation().matrix(), T.translation()
            if self.wnoa:
                W[j] = self.Wl[i] + self.delta[i, 6:]
        return R, p, W

    def _start_prior(self, R, p, W, lam) -> None:
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, p
        key = self.first_key
        vals = gtsam.Values()
        vals.insert(pose_key(key), gtsam.Pose3(M))
        jf = [gtsam.JacobianFactor(pose_key(key), np.diag(np.sqrt(lam[:6])), np.zeros(6), unit_noise(6))]
        if self.wnoa:
            vals.insert(twist_key(key), np.array(W, dtype=float))
            jf.append(gtsam.JacobianFactor(twist_key(key), np.diag(np.sqrt(lam[6:])), np.zeros(6), unit_noise(6)))
        self._prior_f = []
        for f in jf:
            sub = gtsam.Values()
            for k in f.keys():
                sub.insert(k, vals.atPose3(k) if k % 2 == 0 else vals.atVector(k))
            self._prior_f.append(gtsam.LinearContainerFactor(f, sub))

    # -- linearization -------------------------------------------------------------------------
    def _linearize_measurements(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=np.int64)
        if not rows.size:
            return
        has = np.isfinite(self.Z[rows]).any(axis=1)
        made: dict = {int(i): [] for i in rows}
        mr = rows[has]
        if mr.size:
            M = np.zeros((mr.size, 4, 4))
            M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = self.Rl[mr], self.pl[mr], 1.0
            lin = linearize_measurements(self.robot, M, self.Z[mr], loss=self.loss)
            n_used = lin.used.sum(axis=1)
            for j, i in enumerate(mr):
                if lin.valid[j] and n_used[j]:
                    u = lin.used[j]
                    made[int(i)].append(gtsam.JacobianFactor(pose_key(self.key_of(i)), lin.A[j][u], lin.b[j][u],
                                                             unit_noise(int(n_used[j]))))
        by_state = self.user.by_state if self.user is not None else {}
        for i in rows:
            i = int(i)
            key = self.key_of(i)
            nl = []
            if self.wnoa and self.damp[i] > 0:
                nl.append(gtsam.PriorFactorVector(twist_key(key), np.zeros(6),
                                                  gtsam.noiseModel.Isotropic.Sigma(6, 1.0 / np.sqrt(self.damp[i]))))
            nl.extend(by_state.get(key, ()))
            if nl:
                vals = self._values([i])
                made[i].extend(f.linearize(vals) for f in nl)
            self._state_f[key] = [(f, _colsq(f)) for f in made[i]]

    def _motion_factor(self, k: int):
        """The GTSAM motion factor of interval ``k`` (rows k-1, k) with its current link."""
        key = self.key_of(k)
        if self.wnoa:
            return gtsam.WnoaMotionFactorPose3(gtsam.StateData(pose_key(key - 1), twist_key(key - 1), 0.0),
                                               gtsam.StateData(pose_key(key), twist_key(key), float(self.dt[k])),
                                               1.0 / self.link[k])
        return gtsam.BetweenFactorPose3(pose_key(key - 1), pose_key(key), gtsam.Pose3(),
                                        gtsam.noiseModel.Diagonal.Sigmas(1.0 / np.sqrt(self.link[k])))

    def _linearize_intervals(self, ks: np.ndarray) -> None:
        by_interval = self.user.by_interval if self.user is not None else {}
        for k in np.asarray(ks, dtype=np.int64):
            k = int(k)
            key = self.key_of(k)
            vals = self._values([k - 1, k])
            fs = [self._motion_factor(k), *by_interval.get(key, ())]
            self._interval_f[key] = [(lf, _colsq(lf)) for lf in (f.linearize(vals) for f in fs)]

    def _general_active(self) -> list:
        """The user's factors on distant states that are in the system now (all their states in
        the window); those whose oldest state left before their newest came are skipped."""
        if self.user is None:
            return []
        last = self.key0 + self.n - 1
        out = []
        for i, e in enumerate(self.user.entries):
            if max(e.states) - min(e.states) <= 1 or max(e.states) < self.first_key:
                continue
            st = self._general.get(i)
            if st is None and max(e.states) <= last:
                st = self._general[i] = "active" if min(e.states) >= self.key0 else "skipped"
                if st == "skipped":
                    self.user_skipped += 1
            if st == "active":
                out.append((i, e))
        return out

    # -- the linear system -------------------------------------------------------------------------
    def _system(self, rows, extra_values=None) -> tuple[gtsam.GaussianFactorGraph, dict, list]:
        """The linear factors of ``rows`` (their states and the intervals into them within the
        window), the marginal prior and the active distant user factors: (graph, diagonal
        shares per key, [general indices])."""
        a = self.a
        gfg = gtsam.GaussianFactorGraph()
        diag: dict = {}

        def add(f, cs):
            gfg.push_back(f)
            for k, v in cs.items():
                diag[k] = diag.get(k, 0.0) + v

        vals = self._values(range(self.a, self.b))
        for f in self._prior_f:
            lf = f.linearize(vals)
            add(lf, _colsq(lf))
        for i in rows:
            key = self.key_of(i)
            for f, cs in self._state_f.get(key, ()):
                add(f, cs)
            if i > a:
                for f, cs in self._interval_f.get(key, ()):
                    add(f, cs)
        gen = []
        for i, e in self._general_active():
            lf = e.factor.linearize(vals)
            add(lf, _colsq(lf))
            gen.append(i)
        return gfg, diag, gen

    def _ordering(self, rows) -> gtsam.Ordering:
        o = gtsam.Ordering()
        for i in rows:
            for k in self._keys(self.key_of(i)):
                o.push_back(k)
        return o

    def _factor_from(self, j: int) -> None:
        """Linearize and eliminate the whole window with GTSAM (rows before ``j`` are unchanged:
        the same system), the steps through the wildfire rule."""
        a, b = self.a, self.b
        rows = range(a, b)
        gfg, diag, _gen = self._system(rows)
        bn = gfg.eliminateSequential(self._ordering(rows))
        # the compiled engine's pivot test: a pivot below min_pivot of its diagonal entry
        for ci in range(bn.size()):
            cond = bn.at(ci)
            key = int(cond.keys()[0])
            piv = np.diag(np.asarray(cond.R(), dtype=float))[:6] ** 2
            d0 = diag.get(key, np.zeros(6))
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(d0 > 0, piv / d0, -1.0)
            bad = np.flatnonzero(~(ratio > self.min_pivot))
            if bad.size:
                raise RuntimeError(f"Indeterminate linear system: at sample {key // 2} of the window (pivot ratio "
                                   f"{ratio[bad[0]]:.3g}): a direction of the states up to it is constrained by no "
                                   f"factor")
        sol = bn.optimize()
        new = np.empty((b - a, self.s))
        for i in rows:
            key = self.key_of(i)
            new[i - a, :6] = sol.at(pose_key(key))
            if self.wnoa:
                new[i - a, 6:] = sol.at(twist_key(key))
        if not np.isfinite(new).all():
            raise RuntimeError("the window's Gauss-Newton step is not finite")
        self._wildfire(new, j)
        self._exact = new
        self._gfg, self._solution = gfg, sol
        self._marg = None

    def _exact_steps(self) -> None:
        if self._exact_from > self.a and self.n and self._exact is not None:
            n = min(self.n, len(self._exact))
            self.delta[self.a:self.a + n] = self._exact[:n]
            self._exact_from = self.a

    def _interval_d2(self, ks: np.ndarray) -> np.ndarray:
        """Whitened squared error of GTSAM's motion factors into the states of rows ``ks`` at the
        current estimates."""
        out = np.empty(len(ks))
        for j, k in enumerate(ks):
            k = int(k)
            out[j] = 2.0 * self._motion_factor(k).error(self._values([k - 1, k], estimates=True))
        return out

    # -- marginals and marginalization ------------------------------------------------------------
    def marginals(self) -> np.ndarray:
        """(n, s, s) marginal covariances of the window's states from GTSAM's ``Marginals`` of the
        last linearization (at the linearization points)."""
        if self._marg is None:
            if self._gfg is None:
                raise RuntimeError("marginals: the window has not been solved")
            mg = gtsam.Marginals(self._gfg, self._solution)
            self._marg = np.array([mg.jointMarginalCovariance(self._keys(k)).fullMatrix() if self.wnoa
                                   else mg.marginalCovariance(pose_key(k)) for k in self.keys()])
        return self._marg

    def _leave(self, c: int) -> None:
        """Eliminate rows a..c-1 (GTSAM's partial elimination of the factors touching them at the
        linearization points); what remains becomes the marginal prior."""
        a = self.a
        leaving = set()
        for i in range(a, c):
            leaving.update(self._keys(self.key_of(i)))
        vals = self._values(range(a, self.b))
        gfg = gtsam.GaussianFactorGraph()
        keep = []
        for f in self._prior_f:
            if leaving & {int(k) for k in f.keys()}:
                gfg.push_back(f.linearize(vals))
            else:
                keep.append(f)
        for i in range(a, c + 1):
            key = self.key_of(i)
            if i < c:
                for f, _cs in self._state_f.get(key, ()):
                    gfg.push_back(f)
            if i > a:
                for f, _cs in self._interval_f.get(key, ()):
                    gfg.push_back(f)
        for i, e in self._general_active():
            if leaving & set(e.keys):
                gfg.push_back(e.factor.linearize(vals))
                self._general[i] = "used"
        _bn, rest = gfg.eliminatePartialSequential(self._ordering(range(a, c)))
        for r in range(rest.size()):
            f = rest.at(r)
            if f is None:
                continue
            sub = gtsam.Values()
            for k in f.keys():
                k = int(k)
                sub.insert(k, vals.atPose3(k) if k % 2 == 0 else vals.atVector(k))
            keep.append(gtsam.LinearContainerFactor(f, sub))
        self._prior_f = keep
        for i in range(a, c):
            self._state_f.pop(self.key_of(i), None)
        for i in range(a, c + 1):
            self._interval_f.pop(self.key_of(i), None)
        if self._exact is not None:
            self._exact = self._exact[c - a:]
