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

from cablepose.calibration.model import so3_log
from cablepose.models.lie import so3_exp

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
    The poses live in preallocated arrays (no allocation per pose)."""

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
        self._a = self._b = 0  # the poses are rows a..b-1
        self._fit: MotionFit | None = None

    def clear(self) -> None:
        self._a = self._b = 0
        self._fit = None

    def add(self, t: float, R: np.ndarray, p: np.ndarray) -> None:
        if self._b == self._t.size:  # shift the newest max_poses - 1 rows to the front
            k = self.max_poses - 1
            a = self._b - k
            self._t[:k], self._R[:k], self._p[:k] = self._t[a:self._b], self._R[a:self._b], self._p[a:self._b]
            self._a, self._b = max(0, self._a - a), k
        b = self._b
        self._t[b] = t
        self._R[b] = R
        self._p[b] = p
        self._b = b + 1
        self._a = max(self._a, self._b - self.max_poses)
        while self._a < self._b and self._t[self._a] < t - self.history_s:
            self._a += 1
        if self._fit is not None and not (self._fit.ok and t - self._fit.t0 < self.refit_s):
            self._fit = None

    def __len__(self) -> int:
        return self._b - self._a

    def fit(self) -> MotionFit:
        if self._fit is not None:
            return self._fit
        a, b = self._a, self._b
        if b - a < self.min_poses:
            last = (self._t[b - 1], self._R[b - 1].copy(), self._p[b - 1].copy()) if b > a else \
                (np.nan, np.eye(3), np.zeros(3))
            self._fit = MotionFit(*last)
            return self._fit
        t0, R0, p0 = float(self._t[b - 1]), self._R[b - 1].copy(), self._p[b - 1].copy()
        if self.degree == 1 and _fit_cv is not None:  # one compiled pass (the numpy lines below: the reference)
            coef, xtx_inv, s2 = np.empty((2, 6)), np.empty((2, 2)), np.empty(6)
            if _fit_cv(self._t, self._R, self._p, a, b, coef, xtx_inv, s2):
                self._fit = MotionFit(t0, R0, p0, coef, xtx_inv, s2, self.degree)
                return self._fit
        ts = self._t[a:b] - t0
        Y = np.concatenate([so3_log(self._R[a:b] @ R0.T), self._p[a:b] - p0], axis=1)  # (K, 6)
        X = np.vander(ts, self.degree + 1, increasing=True)
        xtx_inv = np.linalg.pinv(X.T @ X)
        coef = xtx_inv @ X.T @ Y
        res = Y - X @ coef
        dof = max(1, ts.size - self.degree - 1)
        s2 = (res * res).sum(axis=0) / dof
        C = np.ascontiguousarray  # the compiled attitude move takes C-ordered arrays (one compiled version)
        self._fit = MotionFit(t0, R0, p0, C(coef), C(xtx_inv), C(s2), self.degree)
        return self._fit
