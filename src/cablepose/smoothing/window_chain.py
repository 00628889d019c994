"""The sliding window's compiled engine: an incremental fixed-lag smoother on a chain (no iSAM2).

A window over a chain of states (pose and, with the WNOA prior, body twist) is the block-
tridiagonal Gauss-Newton system of :mod:`cablepose.smoothing.chain` restricted to the last
states, plus a dense Gaussian prior on the oldest state. This engine keeps that system
factorized and updates it the way iSAM2 updates a Bayes tree, but on the chain's structure:

- every factor is linearized at the *linearization point* of its states (X_lin, kept per state)
  and cached: per state the measurement factor's A^T A and A^T b (the fused compiled
  linearization, robust weights included, eq. 6), per interval the motion factor's 2s x 2s
  information and gradient (GTSAM's ``WnoaMotionFactorPose3`` / ``BetweenFactorPose3``
  re-implemented term for term in :mod:`cablepose.smoothing.chain_kernels`);
- the block Cholesky H = L L^T runs forward in time, so a new sample (a new state at the end of
  the chain) or a relinearized recent state changes only the factors from the first changed
  state on: only that tail is factorized again (the forward elimination is the filter);
- the back-substitution over the window gives the step Delta of every state from its
  linearization point (the estimate is X_lin Exp(Delta), twist + Delta) (the fixed-lag
  smoother);
- a state whose pose step exceeds ``relinearize_tol`` is relinearized (X_lin <- the estimate)
  and the factors touching it are linearized again, at the next iteration or update (iSAM2's
  rule; at most ``max_iterations`` relinearize-and-solve cycles per update);
- states older than the newest time minus the lag leave (the rule of GTSAM's
  ``IncrementalFixedLagSmoother``). Eliminating states 0..m-1 of the factorized chain leaves on
  state m the Schur complement

      Lambda = H_mm^(m-1,m) - M_m-1 M_m-1^T,    eta = g_m^(m-1,m) - M_m-1 y_m-1

  (H^(m-1,m), g^(m-1,m) the motion factor's share of state m, M the forward factor, y the
  forward-substituted right-hand side): the linear factor 1/2 d^T Lambda d - eta^T d in the
  local coordinates d = [Log(T_lin^-1 T), W - W_lin] at state m's linearization point, as
  GTSAM's ``LinearContainerFactor`` of a marginal. The remaining forward factors stay valid.

The rules above (which states, linearization points, relinearization, cycles, wildfire, when
states leave) live in :class:`FixedLagSchedule`; :class:`ChainFixedLag` computes the numbers on
the compiled kernels, :class:`cablepose.smoothing.window_graph.GtsamFixedLag` on GTSAM, so the
window's two engines solve the same problem by the same steps (equal to round-off).

A ``prior_only`` state's weak zero-twist prior (information ``damp``) is the factor
||W / sigma||^2 (GTSAM's ``PriorFactorVector`` at zero): its information and its gradient at the
linearization point.

Marginal covariances of the window's states come from the factors by the backward recursion of
:func:`cablepose.smoothing.chain_kernels.block_marginals` (at the linearization points, as
iSAM2's); the newest state's (the filtered covariance) from its own block, (L L^T)^-1. A pivot
below ``MIN_PIVOT`` of its diagonal raises ``RuntimeError`` ("Indeterminate linear system ...").
"""

from __future__ import annotations

import numpy as np

from cablepose.smoothing import chain_kernels as ck
from cablepose.smoothing.chain import MIN_PIVOT

__all__ = ["ChainFixedLag"]

if ck.available():
    import numba

    _jit = numba.njit(cache=True, nogil=True, error_model="numpy")

    @_jit
    def linear_prior_assemble(R, p, W, Rl, pl, Wl, Lam, eta, D, g):
        """The linear (marginal) factor 1/2 d^T Lam d - eta^T d on the state (R[0], p[0], W[0]),
        d = [Log(T_l^-1 T), W - W_l] (pose only when ``Lam`` is 6 x 6): adds Lam to D[0] and
        eta - Lam d to g[0]."""
        s = Lam.shape[0]
        xi = ck._between_log(Rl, pl, R[0], p[0], False)[0]
        d = np.empty(s)
        for i in range(6):
            d[i] = xi[i]
        for i in range(6, s):
            d[i] = W[0, i - 6] - Wl[i - 6]
        Ld = Lam @ d
        for i in range(s):
            g[0, i] += eta[i] - Ld[i]
            for j in range(s):
                D[0, i, j] += Lam[i, j]

    @_jit
    def motion_intervals(R, p, W, dt, link, ks, wnoa, Hw, gw):
        """The motion factor of each interval k in ``ks`` (states k-1, k), linearized at (R, p, W):
        its information Hw[k] (2s, 2s) and gradient gw[k] (2s) (WNOA with inverse PSD link[k],
        or the random walk with information link[k])."""
        s = 12 if wnoa else 6
        D2 = np.zeros((2, s, s))
        U2 = np.zeros((1, s, s))
        g2 = np.zeros((2, s))
        for j in range(ks.shape[0]):
            k = ks[j]
            D2[:] = 0.0
            U2[:] = 0.0
            g2[:] = 0.0
            if wnoa:
                ck.wnoa_assemble(R[k - 1:k + 1], p[k - 1:k + 1], W[k - 1:k + 1], dt[k:k + 1], link[k:k + 1], D2, U2,
                                 g2, True)
            else:
                ck.between_assemble(R[k - 1:k + 1], p[k - 1:k + 1], link[k:k + 1], D2, U2, g2, True)
            for a in range(s):
                gw[k, a] = g2[0, a]
                gw[k, s + a] = g2[1, a]
                for b in range(s):
                    Hw[k, a, b] = D2[0, a, b]
                    Hw[k, s + a, s + b] = D2[1, a, b]
                    Hw[k, a, s + b] = U2[0, a, b]
                    Hw[k, s + b, a] = U2[0, a, b]

    @_jit
    def assemble_rows(j, b, a, Dm, gm, Hw, gw, damp, Wl, L, Mt, g):
        """Rows j..b-1 of the window [a, b) from the cached factors: L[k] <- the diagonal block
        (measurement, the two motion factors, the zero-twist prior of a prior_only state, with
        information damp[k], linearized at its twist Wl[k]), Mt[k] <- the upper block, g[k] <- the
        gradient (the oldest state's prior is added by the caller)."""
        s = L.shape[1]
        for k in range(j, b):
            for x in range(s):
                g[k, x] = 0.0
                for y in range(s):
                    L[k, x, y] = 0.0
            for x in range(6):
                g[k, x] += gm[k, x]
                for y in range(6):
                    L[k, x, y] += Dm[k, x, y]
            if s == 12 and damp[k] > 0:
                for x in range(6, 12):
                    L[k, x, x] += damp[k]
                    g[k, x] -= damp[k] * Wl[k, x - 6]
            if k > a:  # interval k (k-1, k): its lower-right block
                for x in range(s):
                    g[k, x] += gw[k, s + x]
                    for y in range(s):
                        L[k, x, y] += Hw[k, s + x, s + y]
            if k + 1 < b:  # interval k+1 (k, k+1)
                for x in range(s):
                    g[k, x] += gw[k + 1, x]
                    for y in range(s):
                        L[k, x, y] += Hw[k + 1, x, y]
                        Mt[k, x, y] = Hw[k + 1, x, s + y]

    @_jit
    def tail_factor(L, Mt, g, y, j, b, a, min_pivot):
        """Block Cholesky and forward substitution of rows j..b-1 (rows a..j-1 already factorized):
        in place L[k] <- L_k, Mt[k] <- L_k^-1 U_k, y[k] <- L_k^-1 (g_k - M_k-1 y_k-1). Returns
        (-1, worst pivot ratio), or (k, ratio) at the first pivot below ``min_pivot`` of its
        diagonal entry."""
        s = L.shape[1]
        worst = np.inf
        diag0 = np.empty(s)
        for k in range(j, b):
            for i in range(s):
                diag0[i] = L[k, i, i]
            if k > a:
                for i in range(s):
                    acc_g = 0.0
                    for r in range(s):
                        acc_g += Mt[k - 1, r, i] * y[k - 1, r]
                    g[k, i] -= acc_g
                    for jj in range(i + 1):
                        acc = 0.0
                        for r in range(s):
                            acc += Mt[k - 1, r, i] * Mt[k - 1, r, jj]
                        L[k, i, jj] -= acc
                        if jj != i:
                            L[k, jj, i] -= acc
            # Cholesky of the block (lower), pivots against the block's diagonal before elimination
            for c in range(s):
                acc = L[k, c, c]
                for r in range(c):
                    acc -= L[k, c, r] * L[k, c, r]
                ratio = acc / diag0[c] if diag0[c] > 0 else -1.0
                if ratio < worst:
                    worst = ratio
                if not (ratio > min_pivot):
                    return k, ratio
                ljj = np.sqrt(acc)
                L[k, c, c] = ljj
                for i in range(c + 1, s):
                    acc = L[k, i, c]
                    for r in range(c):
                        acc -= L[k, i, r] * L[k, c, r]
                    L[k, i, c] = acc / ljj
                for i in range(c):
                    L[k, i, c] = 0.0
            for i in range(s):  # y_k
                acc = g[k, i]
                for r in range(i):
                    acc -= L[k, i, r] * y[k, r]
                y[k, i] = acc / L[k, i, i]
            if k < b - 1:  # Mt_k = L_k^-1 U_k
                for c in range(s):
                    for i in range(s):
                        acc = Mt[k, i, c]
                        for r in range(i):
                            acc -= L[k, i, r] * Mt[k, r, c]
                        Mt[k, i, c] = acc / L[k, i, i]
        return -1, worst

    @_jit
    def back_solve(L, Mt, y, a, b, delta, stop_from, wildfire):
        """delta[k] for k = b-1..a: L_k^T delta_k = y_k - Mt_k delta_k+1. Below row ``stop_from``
        (rows whose y did not change) it stops at the first row whose step changes by less than
        ``wildfire`` (GTSAM's wildfire back-substitution; ``wildfire`` 0: the whole window).
        Returns the lowest row solved."""
        s = L.shape[1]
        new = np.empty(s)
        for k in range(b - 1, a - 1, -1):
            for i in range(s):
                acc = y[k, i]
                if k < b - 1:
                    for r in range(s):
                        acc -= Mt[k, i, r] * delta[k + 1, r]
                new[i] = acc
            for i in range(s - 1, -1, -1):
                acc = new[i]
                for r in range(i + 1, s):
                    acc -= L[k, r, i] * new[r]
                new[i] = acc / L[k, i, i]
            change = 0.0
            for i in range(s):
                d = abs(new[i] - delta[k, i])
                if not (d <= change):  # NaN-safe max
                    change = d
                delta[k, i] = new[i]
            if k < stop_from and change < wildfire:
                return k
        return a

    @_jit
    def schur_prior(Hw, gw, Mt, y, c, s):
        """(Lambda, eta) left on state c by eliminating the states before it (module docstring)."""
        Lam = np.empty((s, s))
        eta = np.empty(s)
        for i in range(s):
            acc = gw[c, s + i]
            for r in range(s):
                acc -= Mt[c - 1, r, i] * y[c - 1, r]
            eta[i] = acc
            for j in range(i + 1):
                acc = Hw[c, s + i, s + j]
                for r in range(s):
                    acc -= Mt[c - 1, r, i] * Mt[c - 1, r, j]
                acc2 = Hw[c, s + j, s + i]
                for r in range(s):
                    acc2 -= Mt[c - 1, r, j] * Mt[c - 1, r, i]
                m = 0.5 * (acc + acc2)
                Lam[i, j] = m
                Lam[j, i] = m
        return Lam, eta

    @_jit
    def block_covariance(Lk):
        """(L L^T)^-1 of a lower-triangular block."""
        s = Lk.shape[0]
        Linv = np.zeros((s, s))
        for c in range(s):
            for i in range(c, s):
                acc = 1.0 if i == c else 0.0
                for r in range(c, i):
                    acc -= Lk[i, r] * Linv[r, c]
                Linv[i, c] = acc / Lk[i, i]
        return Linv.T @ Linv

    @_jit
    def condition_numbers(D, rows):
        """sqrt(lambda_max / lambda_min) of the (6, 6) blocks D[rows] (inf when singular)."""
        out = np.empty(rows.shape[0])
        for j in range(rows.shape[0]):
            ev = np.linalg.eigvalsh(D[rows[j]])
            out[j] = np.sqrt(ev[-1] / ev[0]) if ev[0] > 0 else np.inf
        return out


else:

    def condition_numbers(D, rows):
        """sqrt(lambda_max / lambda_min) of the (6, 6) blocks D[rows] (inf when singular)."""
        ev = np.linalg.eigvalsh(D[rows])
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(ev[:, 0] > 0, np.sqrt(ev[:, -1] / ev[:, 0]), np.inf)


class FixedLagSchedule:
    """The fixed-lag smoother's rules, independent of who linearizes and eliminates (see the
    module docstring): the window's states and their linearization points, which states are
    relinearized and when, how many relinearize-and-solve cycles an update takes, the wildfire
    back-substitution's stopping rule, the motion gate and the marginalization time. The numbers
    come from the subclass: :class:`ChainFixedLag` (the compiled chain kernels) or
    :class:`cablepose.smoothing.window_graph.GtsamFixedLag` (GTSAM's linearization and
    elimination of the same factors), so both engines solve the same problem by the same steps.

    ``wnoa``: states pose + twist (s = 12) with WNOA links, else pose only (s = 6) with
    random-walk links; ``m``: the number of measurement channels."""

    _FIELDS: tuple = ("t", "Rl", "pl", "Wl", "delta", "Z", "damp", "link", "dt")

    def __init__(self, lag_s: float, wnoa: bool, m: int, *, relinearize_tol: float = 1e-3, max_iterations: int = 2,
                 min_pivot: float = MIN_PIVOT, wildfire: float = 1e-4, capacity: int = 256,
                 motion_gate_d2: float | None = None):
        self.lag_s = float(lag_s)
        self.wnoa = bool(wnoa)
        self.s = 12 if wnoa else 6
        self.m = int(m)
        self.relinearize_tol, self.max_iterations = float(relinearize_tol), max(1, int(max_iterations))
        self.min_pivot = float(min_pivot)
        self.wildfire = float(wildfire)
        self._exact_from = 0  # the steps of rows from here on are solved against the current factors
        self._alloc(max(16, int(capacity)))
        self.a = self.b = 0  # the window is rows a..b-1 of the arrays
        self.key0 = 0  # key of row a
        self.first_key = 0  # key of the engine's first state
        self._marg = None
        self.iterations = 0  # relinearize-and-solve cycles of the last update
        self.relinearized = 0  # states relinearized over the engine's life
        # the motion prior's own gate (WNOA): a new interval whose whitened error at the estimate
        # exceeds this (chi-square, 12 dof) is an abrupt change of motion; its 1/q is scaled by
        # 12 / d2 and the window re-solved, so the new state follows its readings
        self.motion_gate_d2 = None if motion_gate_d2 is None else float(motion_gate_d2)
        self.last_breaks: list = []  # keys of the states after the intervals loosened by the last update
        #: the user's factors (cablepose.smoothing.user_factors.UserFactors, docs/graph.md), or None
        self.user = None
        self.user_skipped = 0  # user factors left out: a state they touch had left the window

    def set_user_factors(self, user) -> None:
        """The user's factors (:class:`cablepose.smoothing.user_factors.UserFactors`): each is
        linearized by GTSAM at its states' linearization points and joins the window's system
        when its newest state enters."""
        self.user = user if user is not None and len(user) else None

    def _alloc(self, C):
        s, m = self.s, self.m
        self.C = C
        self.t = np.empty(C)
        self.Rl, self.pl, self.Wl = np.empty((C, 3, 3)), np.empty((C, 3)), np.zeros((C, 6))  # linearization points
        self.delta = np.zeros((C, s))  # step from the linearization point (the estimate is Rl Exp(delta))
        self.Z = np.empty((C, m))
        self.damp = np.zeros(C)  # information of a zero-twist prior per state (0: none)
        self.link = np.empty((C, 6))  # motion prior into state k from k-1 (1/q or random-walk information)
        self.dt = np.empty(C)  # time step into state k

    # -- the window ---------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.b - self.a

    def keys(self) -> range:
        return range(self.key0, self.key0 + self.n)

    def row(self, key: int) -> int:
        i = int(key) - self.key0
        if not 0 <= i < self.n:
            raise IndexError(f"sample {key} is not in the window")
        return self.a + i

    def key_of(self, row: int) -> int:
        return self.key0 + int(row) - self.a

    def estimates(self, rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R, p, W) of the estimates of array ``rows`` (linearization point moved by the step;
        the newest state's step is always exact, older ones after completing the
        back-substitution)."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size and rows.min() < self._exact_from:
            self._exact_steps()
        return self._retract(rows)

    def pose(self, key: int) -> tuple[np.ndarray, np.ndarray]:
        R, p, _W = self.estimates([self.row(key)])
        return R[0], p[0]

    def twist(self, key: int) -> np.ndarray:
        return self.estimates([self.row(key)])[2][0]

    def _make_room(self, K: int) -> None:
        if self.b + K <= self.C:
            return
        n = self.n
        old = {name: getattr(self, name) for name in self._FIELDS}
        if n + K > self.C // 2:
            self._alloc(max(2 * self.C, 2 * (n + K)))
        for name, arr in old.items():  # shift the window to the front
            getattr(self, name)[:n] = arr[self.a:self.b].copy()
        self._exact_from = max(0, self._exact_from - self.a)
        self.a, self.b = 0, n

    def start(self, key: int, t: float, R, p, W, z, pose_sigma: float, twist_sigma: float, damp: float = 0.0):
        """The first state, with the weak priors (isotropic ``pose_sigma`` on the pose at R, p,
        ``twist_sigma`` on the twist at W), linear in the local coordinates at that point, as the
        oldest state's prior."""
        if self.n:
            raise RuntimeError("start: the window is not empty")
        self.key0 = self.first_key = int(key)
        lam = np.full(self.s, 1.0 / pose_sigma**2)
        lam[6:] = 1.0 / twist_sigma**2
        self._start_prior(np.array(R, float), np.array(p, float), np.array(W, float), lam)
        if self.user is not None:  # a factor into this state from the one before it cannot join
            self.user_skipped += len(self.user.by_interval.get(int(key), ()))
        self._pending = [(key, t, R, p, W, z, damp, np.zeros(6), 1.0)]

    def _append(self, t, R, p, W, z, damp, link, dt):
        self._make_room(1)
        i = self.b
        self.t[i], self.Rl[i], self.pl[i], self.Wl[i], self.Z[i] = t, R, p, W, z
        self.delta[i] = 0.0
        self.damp[i], self.link[i], self.dt[i] = damp, link, dt
        self.b += 1

    def _relinearize(self, rows: np.ndarray) -> None:
        """Move the linearization points of ``rows`` to their estimates and linearize again the
        factors that touch them."""
        R, p, W = self.estimates(rows)
        self.Rl[rows], self.pl[rows] = R, p
        if self.wnoa:
            self.Wl[rows] = W
        self.delta[rows] = 0.0
        self.relinearized += rows.size
        self._linearize_measurements(rows)
        ks = np.union1d(rows, rows + 1)
        self._linearize_intervals(ks[(ks > self.a) & (ks < self.b)])

    def _wildfire(self, new: np.ndarray, j: int) -> None:
        """Take the exact steps ``new`` (n, s) of rows a..b-1 from the newest row back, stopping
        below row ``j`` at the first row whose step changed by less than ``wildfire``
        (GTSAM's wildfire back-substitution; the rows below keep their steps)."""
        a, b = self.a, self.b
        low = a
        for k in range(b - 1, a - 1, -1):
            d = np.abs(new[k - a] - self.delta[k])
            change = np.inf if np.isnan(d).any() else float(d.max(initial=0.0))
            self.delta[k] = new[k - a]
            if k < j and change < self.wildfire:
                low = k
                break
        self._exact_from = low

    def _cycles(self, first_changed: int, iterations: int, tol: float) -> None:
        """Refactorize from ``first_changed``, then relinearize-and-solve while a pose step
        exceeds ``tol`` (at most ``iterations`` solves in all)."""
        j = max(self.a, first_changed)
        self.iterations = 0
        while True:
            self._factor_from(j)
            self.iterations += 1
            if self.iterations >= iterations:
                return
            moved = np.flatnonzero(np.abs(self.delta[self.a:self.b, :6]).max(axis=1) > tol) + self.a
            if not moved.size:
                return
            self._relinearize(moved)
            j = max(self.a, int(moved[0]) - 1)

    def update(self, new) -> None:
        """Add states ``new`` [(key, t, R, p, W, z, damp, link, dt)] (keys continue the window;
        ``link`` the motion prior into the state: 1/q (WNOA) or the random-walk information; R,
        p, W the prediction), relinearize the states that moved, update the factorization and
        the steps, and marginalize the states older than the lag."""
        new = list(getattr(self, "_pending", [])) + list(new)
        self._pending = []
        self._make_room(len(new))  # before any row index is taken
        b0 = self.b
        try:
            # the states that moved since their linearization (iSAM2's relinearization step)
            j = b0
            if self.n:
                moved = np.flatnonzero(np.abs(self.delta[self.a:self.b, :6]).max(axis=1) > self.relinearize_tol)
                if moved.size:
                    self._relinearize(moved + self.a)
                    j = max(self.a, int(moved[0]) + self.a - 1)
            for key, t, R, p, W, z, damp, link, dt in new:
                if key != self.key0 + self.n:
                    raise RuntimeError(f"key {key} does not continue the window (next is {self.key0 + self.n})")
                self._append(t, R, p, W, z, damp, link, dt)
            rows = np.arange(b0, self.b, dtype=np.int64) if new else np.zeros(0, np.int64)
            if rows.size:
                self._linearize_measurements(rows)
                self._linearize_intervals(rows[rows > self.a])
                j = min(j, max(self.a, b0 - 1))
            if j < self.b:
                self._cycles(j, self.max_iterations, self.relinearize_tol)
            self.last_breaks = []
            if self.motion_gate_d2 is not None and self.wnoa and rows.size:
                ks = rows[rows > self.a]
                broke = set()
                for _ in range(4):  # loosen, re-solve, look again (the estimate moves with each)
                    if not ks.size:
                        break
                    d2 = self._interval_d2(ks)
                    bad = d2 > self.motion_gate_d2
                    if not bad.any():
                        break
                    kb = ks[bad]
                    self.link[kb] *= (12.0 / d2[bad])[:, None]
                    broke.update(int(self.key0 + k - self.a) for k in kb)
                    self._linearize_intervals(kb)
                    self._cycles(max(self.a, int(kb.min()) - 1), max(self.max_iterations, 4), self.relinearize_tol)
                self.last_breaks = sorted(broke)
        except Exception:
            self._recover(b0)
            raise
        self.marginalize(float(self.t[self.b - 1]) - self.lag_s)

    def _recover(self, b0: int) -> None:
        """After a failed update: drop its new states and factorize the window again."""
        self.b = max(self.a, min(self.b, b0))
        self._marg = None
        if self.n:
            try:
                self._factor_from(self.a)
            except Exception:
                self.b = self.a  # unusable: empty (the caller restarts)

    def optimize(self, iterations: int = 3, tol: float | None = None) -> None:
        """Up to ``iterations`` relinearize-and-solve cycles over the window (no new states):
        every state whose pose step exceeds ``tol`` (default: a thousandth of ``relinearize_tol``)
        is relinearized."""
        if not self.n:
            return
        tol = self.relinearize_tol * 1e-3 if tol is None else float(tol)
        for _ in range(max(1, int(iterations))):
            moved = np.flatnonzero(np.abs(self.delta[self.a:self.b, :6]).max(axis=1) > tol) + self.a
            if not moved.size:
                break
            self._relinearize(moved)
            self._factor_from(max(self.a, int(moved[0]) - 1))

    def covariance(self, key: int) -> np.ndarray:
        """Marginal covariance (s, s) of state ``key``."""
        return self.marginals()[self.row(key) - self.a].copy()

    def marginalize(self, t_limit: float) -> int:
        """Eliminate the states with t < ``t_limit`` (never the newest): their marginal (the
        Schur complement) becomes the new oldest state's prior. Returns how many left."""
        a, b = self.a, self.b
        m = int(np.searchsorted(self.t[a:b], t_limit, side="left"))
        m = min(m, self.n - 1)
        if m <= 0:
            return 0
        self._leave(a + m)
        self.a = a + m
        self.key0 += m
        if self._marg is not None:
            self._marg = self._marg[m:]
        return m

    # -- the numbers (subclasses) ---------------------------------------------------------------
    def _start_prior(self, R, p, W, lam) -> None:
        raise NotImplementedError

    def _retract(self, rows: np.ndarray):
        raise NotImplementedError

    def _linearize_measurements(self, rows: np.ndarray) -> None:
        raise NotImplementedError

    def _linearize_intervals(self, ks: np.ndarray) -> None:
        raise NotImplementedError

    def _factor_from(self, j: int) -> None:
        raise NotImplementedError

    def _exact_steps(self) -> None:
        raise NotImplementedError

    def _interval_d2(self, ks: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _leave(self, c: int) -> None:
        raise NotImplementedError

    def marginals(self) -> np.ndarray:
        raise NotImplementedError


class ChainFixedLag(FixedLagSchedule):
    """Incremental fixed-lag smoother over a chain of states on the compiled chain kernels (see
    the module docstring).

    ``sig``, ``is_angle``, ``geometry``, ``loss_code``, ``loss_threshold``: the measurement model
    as :class:`cablepose.smoothing.chain.ChainProblem` takes it. User factors on one state or on
    two consecutive ones (:attr:`UserFactors.chain`): GTSAM linearizes them at the linearization
    points and their A^T A, A^T b join the state's block or the interval's block."""

    _FIELDS = FixedLagSchedule._FIELDS + ("Dm", "gm", "Du", "gu", "Hw", "gw", "L", "Mt", "g", "y")

    def __init__(self, lag_s: float, wnoa: bool, sig, is_angle, geometry, loss_code: int, loss_threshold: float,
                 *, relinearize_tol: float = 1e-3, max_iterations: int = 2, min_pivot: float = MIN_PIVOT,
                 wildfire: float = 1e-4, capacity: int = 256, motion_gate_d2: float | None = None):
        if not ck.available():
            raise ValueError("the chain window needs numba (pip install 'numba>=0.59'); use engine='gtsam'")
        self.sig = np.ascontiguousarray(sig, dtype=float)
        super().__init__(lag_s, wnoa, self.sig.size, relinearize_tol=relinearize_tol, max_iterations=max_iterations,
                         min_pivot=min_pivot, wildfire=wildfire, capacity=capacity, motion_gate_d2=motion_gate_d2)
        self._sig = np.ascontiguousarray(np.tile(self.sig, (64, 1)))
        self.is_angle = np.ascontiguousarray(is_angle, dtype=np.bool_)
        self.geometry = geometry
        self.loss_code, self.loss_threshold = int(loss_code), float(loss_threshold)
        self.prior = None  # (R (3,3), p (3,), W (6,), Lambda (s,s), eta (s,)) on the oldest state

    def set_user_factors(self, user) -> None:
        if user is not None and len(user) and not user.chain:
            raise ValueError("the chain window takes user factors on one sample or two consecutive ones; "
                             "use engine='gtsam'")
        super().set_user_factors(user)

    def _alloc(self, C):
        super()._alloc(C)
        s = self.s
        self.Dm, self.gm = np.zeros((C, 6, 6)), np.zeros((C, 6))  # measurement factor per state
        self.Du, self.gu = np.zeros((C, s, s)), np.zeros((C, s))  # the user's factors on one state
        self.Hw, self.gw = np.zeros((C, 2 * s, 2 * s)), np.zeros((C, 2 * s))  # motion factor into state k
        self.L, self.Mt = np.zeros((C, s, s)), np.zeros((C, s, s))  # block Cholesky factors
        self.g, self.y = np.zeros((C, s)), np.zeros((C, s))

    def _start_prior(self, R, p, W, lam) -> None:
        self.prior = (R, p, W, np.diag(lam), np.zeros(self.s))

    def _retract(self, rows: np.ndarray):
        return ck.retract(np.ascontiguousarray(self.Rl[rows]), np.ascontiguousarray(self.pl[rows]),
                          np.ascontiguousarray(self.Wl[rows]), np.ascontiguousarray(self.delta[rows]), 1.0)

    # -- linearization -------------------------------------------------------------------------
    def _linearize_measurements(self, rows: np.ndarray) -> None:
        self.Dm[rows] = 0.0
        self.gm[rows] = 0.0
        if self.user is not None:
            self._linearize_user_states(rows)
        Zr = self.Z[rows]
        rows = rows[np.isfinite(Zr).any(axis=1)]
        K = rows.size
        if not K:
            return
        u = np.empty((K, self.m))
        w = np.empty((K, self.m))
        valid = np.empty(K, dtype=np.bool_)
        cost = np.empty(K)
        if self._sig.shape[0] < K:
            self._sig = np.ascontiguousarray(np.tile(self.sig, (2 * K, 1)))
        ck.measurement_assemble(self.Rl, self.pl, rows, np.ascontiguousarray(self.Z[rows]), self._sig[:K], self.is_angle,
                                self.loss_code, self.loss_threshold, *self.geometry, self.Dm, self.gm, True, u, w,
                                valid, cost)

    def _state_values(self, rows):
        """GTSAM Values of the linearization points of ``rows`` (pose and twist keys)."""
        import gtsam

        vals = gtsam.Values()
        for i in rows:
            key = self.key_of(i)
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = self.Rl[i], self.pl[i]
            vals.insert(2 * key, gtsam.Pose3(M))
            if self.wnoa:
                vals.insert(2 * key + 1, np.array(self.Wl[i], dtype=float))
        return vals

    def _linearize_user_states(self, rows: np.ndarray) -> None:
        """The user's factors on one state of ``rows``, linearized by GTSAM at the linearization
        point: A^T A and A^T b into the state's user block (GTSAM's whitened blocks)."""
        by_state = self.user.by_state
        for i in rows:
            self.Du[i] = 0.0
            self.gu[i] = 0.0
            key = self.key_of(i)
            fs = by_state.get(key)
            if fs:
                H, g = self.user.normal_blocks(fs, self._state_values([i]), {key: 0}, self.s)
                self.Du[i] += H
                self.gu[i] += g

    def _linearize_intervals(self, ks: np.ndarray) -> None:
        if not ks.size:
            return
        motion_intervals(self.Rl, self.pl, self.Wl, self.dt, self.link, ks.astype(np.int64), self.wnoa, self.Hw,
                         self.gw)
        if self.user is not None:
            by_interval = self.user.by_interval
            for k in ks:
                key = self.key_of(k)
                fs = by_interval.get(key)
                if fs:
                    H, g = self.user.normal_blocks(fs, self._state_values([k - 1, k]), {key - 1: 0, key: self.s},
                                                   2 * self.s)
                    self.Hw[k] += H
                    self.gw[k] += g

    def _factor_from(self, j: int) -> None:
        """Assemble and factorize rows j..b-1 and solve for the steps of the whole window."""
        a, b = self.a, self.b
        assemble_rows(j, b, a, self.Dm, self.gm, self.Hw, self.gw, self.damp, self.Wl, self.L, self.Mt, self.g)
        if self.user is not None:
            self.L[j:b] += self.Du[j:b]
            self.g[j:b] += self.gu[j:b]
        if j == a:
            Rl, pl, Wl, Lam, eta = self.prior
            linear_prior_assemble(self.Rl[a:a + 1], self.pl[a:a + 1], self.Wl[a:a + 1], Rl, pl, Wl, Lam, eta,
                                  self.L[a:a + 1], self.g[a:a + 1])
        k, ratio = tail_factor(self.L, self.Mt, self.g, self.y, j, b, a, self.min_pivot)
        if k >= 0:
            raise RuntimeError(f"Indeterminate linear system: at sample {self.key0 + int(k) - a} of the window "
                               f"(pivot ratio {ratio:.3g}): a direction of the states up to it is constrained by no "
                               f"factor")
        low = back_solve(self.L, self.Mt, self.y, a, b, self.delta, j, self.wildfire)
        self._exact_from = low  # rows from here on hold the exact step
        if not np.isfinite(self.delta[low:b]).all():
            raise RuntimeError("the window's Gauss-Newton step is not finite")
        self._marg = None

    def _exact_steps(self) -> None:
        """Complete the back-substitution over the whole window (after wildfire stops)."""
        if self._exact_from > self.a and self.n:
            back_solve(self.L, self.Mt, self.y, self.a, self.b, self.delta, self.b, -1.0)
            self._exact_from = self.a

    def _interval_d2(self, ks: np.ndarray) -> np.ndarray:
        """Whitened squared error e^T Q^-1 e of the WNOA factors into the states of rows ``ks``
        at the current estimates."""
        out = np.empty(ks.size)
        z3, z2 = np.zeros((1, 1, 1)), np.zeros((1, 1))
        d2 = np.empty(1)
        for i, k in enumerate(ks):
            R, p, W = self.estimates(np.array([k - 1, k]))
            ck.wnoa_assemble_robust(np.ascontiguousarray(R), np.ascontiguousarray(p), np.ascontiguousarray(W),
                                    self.dt[k:k + 1], self.link[k:k + 1], 0.0, z3, z3, z2, False, d2)
            out[i] = d2[0]
        return out

    # -- marginals and marginalization ------------------------------------------------------------
    def marginals(self) -> np.ndarray:
        """(n, s, s) marginal covariances of the window's states (tangent [omega, v], then the
        twist) from the factors (at the linearization points)."""
        if self._marg is None:
            a, b = self.a, self.b
            self._marg = ck.block_marginals(np.ascontiguousarray(self.L[a:b]), np.ascontiguousarray(self.Mt[a:b]))
        return self._marg

    def covariance(self, key: int) -> np.ndarray:
        """Marginal covariance (s, s) of state ``key``; the newest state's (the filtered
        covariance) from its own Cholesky block alone, (L L^T)^-1."""
        i = self.row(key)
        if i == self.b - 1 and self._marg is None:
            return block_covariance(self.L[i])
        return self.marginals()[i - self.a].copy()

    def _leave(self, c: int) -> None:
        Lam, eta = schur_prior(self.Hw, self.gw, self.Mt, self.y, c, self.s)
        self.prior = (self.Rl[c].copy(), self.pl[c].copy(), self.Wl[c].copy(), Lam, eta)
