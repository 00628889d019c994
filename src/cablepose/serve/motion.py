"""Short-horizon motion model of the stream: a local polynomial fit of the last solved poses.

The serve estimator moves readings in time (a reading is used at the time it describes) and
predicts the pose forward to a control instant with it. The fit is in world-frame increments
relative to the newest pose T0 = (R0, p0): phi_k = Log(R_k R0^T), p_k - p0, each component a
least-squares polynomial in tau = t_k - t0 of degree 1 (``"cv"``, constant velocity: the mean of
the smoothers' WNOA prior) over the poses of the last ``history_s`` seconds. (Degree 2 was tried
and is not offered: on the 1 kHz swing with a 10 ms AHRS delay the compensated readings feed
the fit and the quadratic extrapolation runs away, 75 deg of error; constant velocity over 60 ms
gives 0.64 deg. A fit over 30 ms ran away as well, hence the 60 ms default.)
A displacement between two instants is the difference of the fitted polynomial; its variance
is the fit's (residual variance times g^T (X^T X)^-1 g) plus the white-noise-on-acceleration
growth q h^3 / 3 over the horizon h (q: ``psd``, rad^2/s^3 and m^2/s^3).
"""

from __future__ import annotations

import numpy as np

from cablepose.models.lie import so3_exp, so3_log

__all__ = ["MotionFit", "PoseHistory", "MOTION_MODELS"]

MOTION_MODELS = ("cv",)

try:  # the compiled fit (numba optional: the numpy fit otherwise)
    from cablepose.solvers.serve_kernel import fit_cv as _fit_cv
except ImportError:  # pragma: no cover - numba missing
    _fit_cv = None


class MotionFit:
    """A fitted local motion (see the module docstring). ``ok`` is False with too few poses."""

    def __init__(self, t0, R0, p0, coef=None, xtx_inv=None, s2=None, degree=1):
        self.t0, self.R0, self.p0 = t0, R0, p0
        self.coef, self.xtx_inv, self.s2, self.degree = coef, xtx_inv, s2, degree
        self._rate = None

    @property
    def ok(self) -> bool:
        return self.coef is not None

    def rate(self) -> float:
        """The fitted rotation rate at t0 (rad/s; inf without a fit)."""
        if self.coef is None:
            return float("inf")
        if self._rate is None:
            c = self.coef[1]
            self._rate = float(np.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]))
        return self._rate

    def _g(self, tau: float) -> np.ndarray:
        return np.array([1.0, tau, tau * tau][: self.degree + 1])

    def displacement(self, t_from: float, t_to: float):
        """(dphi (3,), dp (3,), var (6,) of [dphi, dp]) from t_from to t_to (world frame)."""
        g = self._g(t_to - self.t0) - self._g(t_from - self.t0)
        d = g @ self.coef  # (6,)
        var = self.s2 * float(g @ self.xtx_inv @ g)
        return d[:3], d[3:], var

    def rotate(self, R: np.ndarray, t_from: float, t_to: float) -> np.ndarray:
        """R moved from t_from to t_to: Exp(dphi) R."""
        dphi, _, _ = self.displacement(t_from, t_to)
        return so3_exp(dphi[None])[0] @ R

    def pose_at(self, t: float):
        """(R, p) of the fit at t, anchored at the newest pose (its own value at t0)."""
        dphi, dp, _ = self.displacement(self.t0, t)
        return so3_exp(dphi[None])[0] @ self.R0, self.p0 + dp


class PoseHistory:
    """The last solved poses (t, R, p) of the stream and their fit (:class:`MotionFit`), refitted
    when it is ``refit_s`` old (a fit is a polynomial in time: an older one extrapolates further).
    The poses live in preallocated arrays (no allocation per pose), and so does the state: ``hist``
    = [a, b, fit state, fit version, min_poses, max_poses] (the poses are rows a..b-1; fit state 0:
    none, 1: fitted, 2: too few poses) and the fit itself (``fit_t0``, ``fit_coef``, ``fit_xtx``,
    ``fit_s2``, ``fit_R0``, ``fit_p0``), so that the serve estimator's one compiled call per packet
    (:func:`cablepose.solvers.serve_kernel.lean_packet`: its twins :func:`history_add` and
    :func:`history_fit`) reads and updates the same history as these methods."""

    def __init__(self, history_s: float = 0.06, model: str = "cv", max_poses: int = 256, min_poses: int = 4,
                 refit_s: float = 0.005):
        if model not in MOTION_MODELS:
            raise ValueError(f"motion model: expected one of {MOTION_MODELS}, got {model!r}")
        if not history_s > 0:
            raise ValueError(f"history_s: must be > 0, got {history_s}")
        self.history_s = float(history_s)
        self.degree = 1 if model == "cv" else 2
        self.min_poses = max(int(min_poses), self.degree + 2)
        self.refit_s = float(refit_s)  # a fit is reused for this long (the rate changes slowly; fits cost)
        self.max_poses = int(max_poses)
        cap = 2 * self.max_poses
        self._t = np.empty(cap)
        self._R = np.empty((cap, 3, 3))
        self._p = np.empty((cap, 3))
        self.hist = np.array([0, 0, 0, 0, self.min_poses, self.max_poses], dtype=np.int64)
        self.fit_t0 = np.full(1, np.nan)
        d = self.degree + 1
        self.fit_coef, self.fit_xtx, self.fit_s2 = np.zeros((d, 6)), np.zeros((d, d)), np.zeros(6)
        self.fit_R0, self.fit_p0 = np.eye(3), np.zeros(3)
        self._fit: MotionFit | None = None  # the MotionFit of fit version self._fit_version
        self._fit_version = -1

    def clear(self) -> None:
        self.hist[0] = self.hist[1] = self.hist[2] = 0
        self.hist[3] += 1

    def add(self, t: float, R: np.ndarray, p: np.ndarray) -> None:
        h = self.hist
        a, b = int(h[0]), int(h[1])
        if b == self._t.size:  # shift the newest max_poses - 1 rows to the front
            k = self.max_poses - 1
            s = b - k
            self._t[:k], self._R[:k], self._p[:k] = self._t[s:b], self._R[s:b], self._p[s:b]
            a, b = max(0, a - s), k
        self._t[b] = t
        self._R[b] = R
        self._p[b] = p
        b += 1
        a = max(a, b - self.max_poses)
        while a < b and self._t[a] < t - self.history_s:
            a += 1
        h[0], h[1] = a, b
        if h[2] != 0 and not (h[2] == 1 and t - self.fit_t0[0] < self.refit_s):
            h[2] = 0

    def __len__(self) -> int:
        return int(self.hist[1] - self.hist[0])

    def fit(self) -> MotionFit:
        h = self.hist
        if h[2] == 0:
            self._refit()
        if self._fit is None or self._fit_version != h[3]:
            C = np.copy  # the fit's own arrays (C-ordered: the compiled attitude move takes them)
            t0, R0, p0 = float(self.fit_t0[0]), C(self.fit_R0), C(self.fit_p0)
            self._fit = (MotionFit(t0, R0, p0, C(self.fit_coef), C(self.fit_xtx), C(self.fit_s2), self.degree)
                         if h[2] == 1 else MotionFit(t0, R0, p0))
            self._fit_version = int(h[3])
        return self._fit

    def _refit(self) -> None:
        h = self.hist
        a, b = int(h[0]), int(h[1])
        if b - a < self.min_poses:
            if b > a:
                self.fit_t0[0], self.fit_R0[:], self.fit_p0[:] = self._t[b - 1], self._R[b - 1], self._p[b - 1]
            else:
                self.fit_t0[0], self.fit_R0[:], self.fit_p0[:] = np.nan, np.eye(3), 0.0
            h[2], h[3] = 2, h[3] + 1
            return
        t0, R0, p0 = float(self._t[b - 1]), self._R[b - 1].copy(), self._p[b - 1].copy()
        self.fit_t0[0], self.fit_R0[:], self.fit_p0[:] = t0, R0, p0
        if self.degree == 1 and _fit_cv is not None:  # one compiled pass (the numpy lines below: the reference)
            if _fit_cv(self._t, self._R, self._p, a, b, self.fit_coef, self.fit_xtx, self.fit_s2):
                h[2], h[3] = 1, h[3] + 1
                return
        ts = self._t[a:b] - t0
        Y = np.concatenate([so3_log(self._R[a:b] @ R0.T), self._p[a:b] - p0], axis=1)  # (K, 6)
        X = np.vander(ts, self.degree + 1, increasing=True)
        xtx_inv = np.linalg.pinv(X.T @ X)
        coef = xtx_inv @ X.T @ Y
        res = Y - X @ coef
        dof = max(1, ts.size - self.degree - 1)
        self.fit_coef[:], self.fit_xtx[:], self.fit_s2[:] = coef, xtx_inv, (res * res).sum(axis=0) / dof
        h[2], h[3] = 1, h[3] + 1
