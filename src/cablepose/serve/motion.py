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

from collections import deque

import numpy as np

from cablepose.models.lie import so3_exp, so3_log

__all__ = ["MotionFit", "PoseHistory", "MOTION_MODELS"]

MOTION_MODELS = ("cv",)


class MotionFit:
    """A fitted local motion (see the module docstring). ``ok`` is False with too few poses."""

    def __init__(self, t0, R0, p0, coef=None, xtx_inv=None, s2=None, degree=1):
        self.t0, self.R0, self.p0 = t0, R0, p0
        self.coef, self.xtx_inv, self.s2, self.degree = coef, xtx_inv, s2, degree

    @property
    def ok(self) -> bool:
        return self.coef is not None

    def rate(self) -> float:
        """The fitted rotation rate at t0 (rad/s; inf without a fit)."""
        if self.coef is None:
            return float("inf")
        return float(np.linalg.norm(self.coef[1, :3]))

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
    when it is ``refit_s`` old (a fit is a polynomial in time: an older one extrapolates further)."""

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
        self._buf: deque = deque(maxlen=int(max_poses))
        self._fit: MotionFit | None = None

    def clear(self) -> None:
        self._buf.clear()
        self._fit = None

    def add(self, t: float, R: np.ndarray, p: np.ndarray) -> None:
        self._buf.append((float(t), np.array(R, dtype=float), np.array(p, dtype=float)))
        while self._buf and self._buf[0][0] < t - self.history_s:
            self._buf.popleft()
        if self._fit is not None and not (self._fit.ok and t - self._fit.t0 < self.refit_s):
            self._fit = None

    def __len__(self) -> int:
        return len(self._buf)

    def fit(self) -> MotionFit:
        if self._fit is not None:
            return self._fit
        if len(self._buf) < self.min_poses:
            last = self._buf[-1] if self._buf else (np.nan, np.eye(3), np.zeros(3))
            self._fit = MotionFit(*last)
            return self._fit
        t0, R0, p0 = self._buf[-1]
        ts = np.array([b[0] for b in self._buf]) - t0
        Rs = np.array([b[1] for b in self._buf])
        ps = np.array([b[2] for b in self._buf])
        Y = np.concatenate([so3_log(Rs @ R0.T), ps - p0], axis=1)  # (K, 6)
        X = np.vander(ts, self.degree + 1, increasing=True)
        xtx_inv = np.linalg.pinv(X.T @ X)
        coef = xtx_inv @ X.T @ Y
        res = Y - X @ coef
        dof = max(1, ts.size - self.degree - 1)
        s2 = (res * res).sum(axis=0) / dof
        self._fit = MotionFit(t0, R0, p0, coef, xtx_inv, s2, self.degree)
        return self._fit
