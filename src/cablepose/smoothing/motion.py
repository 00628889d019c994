"""Motion priors between consecutive poses, for the smoothers.

- ``random_walk`` (default): a zero-mean ``BetweenFactorPose3`` between poses k and k+1 whose
  standard deviations scale with the time step: angular_rate_radps * dt on the rotation,
  speed_mps * dt on the translation (tangent [omega, v] of T_k^-1 T_k+1).
- ``constant_velocity``: the twist per second stays constant: a factor on poses k-1, k, k+1
  with error Log(T_k^-1 T_k+1)/dt_2 - Log(T_k-1^-1 T_k)/dt_1 and standard deviations
  angular_accel_radps2 and accel_mps2 times (dt_1 + dt_2)/2, plus the random walk (weakly,
  with ``speed_mps``/``angular_rate_radps``) so that every pair stays linked.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import gtsam
import numpy as np

__all__ = ["MotionPrior", "between_factor", "constant_velocity_factor", "motion_factors"]

MODELS = ("random_walk", "constant_velocity")


@dataclass(frozen=True)
class MotionPrior:
    speed_mps: float = 0.01  # the paper's path speed (1 cm/s)
    angular_rate_radps: float = 0.01
    model: str = "random_walk"
    accel_mps2: float = 0.01
    angular_accel_radps2: float = 0.01
    min_dt_s: float = 1e-4  # time steps below this are treated as this (sigmas stay > 0)

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"MotionPrior.model: expected one of {MODELS}, got {self.model!r}")
        for f in ("speed_mps", "angular_rate_radps", "accel_mps2", "angular_accel_radps2", "min_dt_s"):
            if not getattr(self, f) > 0:
                raise ValueError(f"MotionPrior.{f}: must be > 0, got {getattr(self, f)}")

    def between_sigmas(self, dt_s: float) -> np.ndarray:
        dt = max(float(dt_s), self.min_dt_s)
        return np.array([self.angular_rate_radps * dt] * 3 + [self.speed_mps * dt] * 3)


def between_factor(k0: int, k1: int, dt_s: float, prior: MotionPrior) -> gtsam.BetweenFactorPose3:
    """Zero-mean random-walk factor between poses k0 and k1 (C++, no Python callback)."""
    return gtsam.BetweenFactorPose3(k0, k1, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(prior.between_sigmas(dt_s)))


def _cv_error(dt1: float, dt2: float, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    k0, k1, k2 = this.keys()
    T0, T1, T2 = values.atPose3(k0), values.atPose3(k1), values.atPose3(k2)
    if H is None:
        return gtsam.Pose3.Logmap(T1.between(T2)) / dt2 - gtsam.Pose3.Logmap(T0.between(T1)) / dt1
    Ha0, Ha1, Hb1, Hb2, La, Lb = (np.zeros((6, 6), order="F") for _ in range(6))
    d1 = T0.between(T1, Ha0, Ha1)
    d2 = T1.between(T2, Hb1, Hb2)
    e = gtsam.Pose3.Logmap(d2, Lb) / dt2 - gtsam.Pose3.Logmap(d1, La) / dt1
    H[0] = -(La @ Ha0) / dt1
    H[1] = (Lb @ Hb1) / dt2 - (La @ Ha1) / dt1
    H[2] = (Lb @ Hb2) / dt2
    return e


def constant_velocity_factor(k0: int, k1: int, k2: int, dt1_s: float, dt2_s: float, prior: MotionPrior):
    dt1, dt2 = max(dt1_s, prior.min_dt_s), max(dt2_s, prior.min_dt_s)
    s = 0.5 * (dt1 + dt2)
    sig = np.array([prior.angular_accel_radps2 * s] * 3 + [prior.accel_mps2 * s] * 3)
    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(sig), [k0, k1, k2], functools.partial(_cv_error, dt1, dt2))


def motion_factors(t: np.ndarray, prior: MotionPrior, key0: int = 0) -> gtsam.NonlinearFactorGraph:
    """All motion-prior factors of a trajectory with sample times t (keys key0 .. key0+N-1)."""
    g = gtsam.NonlinearFactorGraph()
    dt = np.diff(np.asarray(t, dtype=float))
    for k, d in enumerate(dt):
        g.add(between_factor(key0 + k, key0 + k + 1, d, prior))
    if prior.model == "constant_velocity":
        for k in range(1, len(dt)):
            g.add(constant_velocity_factor(key0 + k - 1, key0 + k, key0 + k + 1, dt[k - 1], dt[k], prior))
    return g
