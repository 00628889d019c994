"""Robust losses (M-estimators) on whitened residuals: the one :class:`RobustLoss` of every
estimator (DK, batch, the smoother, the window, the compiled kernels' ``k``).

The weights and losses are GTSAM's ``noiseModel.mEstimator`` formulas (checked against GTSAM in
``tests/test_factors.py``), applied per channel: e is one channel's whitened residual
r_i / sigma_i and k the tuning constant in those whitened units.

- ``huber``:  rho(e) = e^2 / 2 for |e| <= k, k |e| - k^2 / 2 beyond; w(e) = min(1, k / |e|).
- ``cauchy``: rho(e) = k^2 / 2 log(1 + e^2 / k^2); w(e) = k^2 / (k^2 + e^2).
- ``none``:   rho(e) = e^2 / 2, w = 1 (least squares, the paper's eq. 7).

Gauss-Newton with these weights is iteratively reweighted least squares: the step solves
(J^T W J) dxi = -J^T W r with W = diag(w(e_i)) / sigma_i^2, which is exactly what GTSAM's
``noiseModel.Robust`` does to each (one-channel) factor when it linearizes.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = ["LOSSES", "DEFAULT_K", "DEFAULT_LOSS", "RobustLoss", "as_loss", "robust_noise_model"]

LOSSES = ("none", "huber", "cauchy")
#: GTSAM's and the textbook's 95 %-efficiency constants (whitened units).
DEFAULT_K = {"huber": 1.345, "cauchy": 2.3849}


@dataclass(frozen=True)
class RobustLoss:
    """A per-channel robust loss: ``name`` in :data:`LOSSES`, ``k`` in whitened units."""

    name: str = "none"
    k: float | None = None

    def __post_init__(self):
        if self.name not in LOSSES:
            raise ValueError(f"loss: expected one of {LOSSES}, got {self.name!r}")
        if self.name != "none":
            k = DEFAULT_K[self.name] if self.k is None else float(self.k)
            if not (np.isfinite(k) and k > 0):
                raise ValueError(f"loss {self.name}: the tuning constant k must be finite and > 0, got {self.k}")
            object.__setattr__(self, "k", k)

    @property
    def active(self) -> bool:
        return self.name != "none"

    def weight(self, e: np.ndarray) -> np.ndarray:
        """IRLS weights w(e) (same shape as e; NaN where e is NaN)."""
        e = np.asarray(e, dtype=float)
        if self.name == "none":
            return np.where(np.isnan(e), np.nan, 1.0)
        if self.name == "huber":
            a = np.abs(e)
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.where(a <= self.k, 1.0, self.k / a)
        k2 = self.k * self.k
        return k2 / (k2 + e * e)

    def rho(self, e: np.ndarray) -> np.ndarray:
        """The loss rho(e) per channel (e^2 / 2 for ``none``)."""
        e = np.asarray(e, dtype=float)
        if self.name == "none":
            return 0.5 * e * e
        if self.name == "huber":
            a = np.abs(e)
            return np.where(a <= self.k, 0.5 * e * e, self.k * a - 0.5 * self.k * self.k)
        k2 = self.k * self.k
        return 0.5 * k2 * np.log1p(e * e / k2)

    @property
    def tuning(self) -> float:
        """``k`` as the compiled kernels take it (a float; 1.0 for ``none``, where it is unused)."""
        return 1.0 if self.k is None else float(self.k)

    def noise_model(self, base):
        """GTSAM's equivalent noise model: ``noiseModel.Robust`` around ``base`` (``base`` for none)."""
        import gtsam

        if not self.active:
            return base
        est = gtsam.noiseModel.mEstimator
        m = est.Huber.Create(self.k) if self.name == "huber" else est.Cauchy.Create(self.k)
        return gtsam.noiseModel.Robust.Create(m, base)

    def __str__(self) -> str:
        return self.name if self.name == "none" else f"{self.name}(k={self.k:g})"


def as_loss(loss) -> RobustLoss:
    """A :class:`RobustLoss` from a name (``"huber"``), a (name, k) pair, or a RobustLoss."""
    if isinstance(loss, RobustLoss):
        return loss
    if loss is None:
        return RobustLoss("none")
    if isinstance(loss, str):
        return RobustLoss(loss)
    name, k = loss
    return RobustLoss(name, k)


#: The estimators' default loss, chosen by measurement (``experiments/trust_accuracy.py``).
DEFAULT_LOSS = "none"


@functools.lru_cache(maxsize=1024)
def robust_noise_model(loss: RobustLoss, sigma: float):
    """GTSAM's ``noiseModel.Robust`` of one channel (shared: noise models are immutable)."""
    import gtsam

    return loss.noise_model(gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)))
