"""Motion priors between consecutive samples, for the smoothers (all C++ GTSAM factors).

- ``wnoa`` (default): white noise on acceleration, the constant-velocity Gaussian-process
  prior (Barfoot, Tong, Sarkka, RSS 2014; Anderson, Barfoot, IROS 2015). The state of sample
  k is its pose T_k (Pose3) and its body twist varpi_k = [omega, v] (rad/s, m/s, body frame).
  Consecutive states are linked by GTSAM's ``WnoaMotionFactorPose3`` with error
  [Log(T_k^-1 T_k+1) - dt varpi_k ; J_r^-1 varpi_k+1 - varpi_k] and covariance
  Q(dt) = [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) diag(q): q (6,) is the power spectral density
  of the body acceleration, rad^2/s^3 on the rotation, m^2/s^3 on the translation.
- ``random_walk``: a zero-mean ``BetweenFactorPose3`` between poses k and k+1 with standard
  deviations ``rw_rot * sqrt(dt)`` (rad) and ``rw_trans * sqrt(dt)`` (m) on the tangent
  [omega, v] of T_k^-1 T_k+1 (a Brownian pose), so the prior's strength does not change with
  the sampling rate. ``rw_rot`` / ``rw_trans`` are the std after one second (rad/sqrt(s),
  m/sqrt(s)); the defaults equal the former 1 cm/s, 0.01 rad/s prior at 100 Hz.

The former ``constant_velocity`` model (a Python callback on three poses plus a hidden random
walk) is replaced by ``wnoa``, which is a proper constant-velocity prior without a hidden term.

Keys: sample k's pose is ``pose_key(k) = 2k`` and its twist ``twist_key(k) = 2k + 1``, so
sorting the keys gives the chain order (x0, v0, x1, v1, ...). Random walk uses pose keys only.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np

from cablepose.models.lie import se3_log

__all__ = [
    "MotionPrior",
    "MODELS",
    "pose_key",
    "twist_key",
    "between_factor",
    "wnoa_factor",
    "wnoa_covariance",
    "motion_factors",
    "initial_twists",
]

MODELS = ("wnoa", "random_walk")


def pose_key(k):
    """Key of sample k's pose (int or integer array)."""
    return 2 * k


def twist_key(k):
    """Key of sample k's body twist [omega, v] (WNOA only)."""
    return 2 * k + 1


@dataclass(frozen=True)
class MotionPrior:
    """Motion prior of the smoothers. ``psd_rot`` / ``psd_trans``: WNOA power spectral density
    q of the body acceleration (rad^2/s^3, m^2/s^3); None = choose it from the data (the
    smoother calls :mod:`cablepose.smoothing.psd`). ``psd`` (6,) overrides both per axis."""

    model: str = "wnoa"
    psd_rot: float | None = None
    psd_trans: float | None = None
    psd: tuple | None = None  # per axis [omega_x, omega_y, omega_z, v_x, v_y, v_z]
    rw_rot: float = 1e-3  # random walk: rad / sqrt(s)
    rw_trans: float = 1e-3  # random walk: m / sqrt(s)
    min_dt_s: float = 1e-6  # time steps below this are treated as this (covariances stay > 0)

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"MotionPrior.model: expected one of {MODELS}, got {self.model!r}")
        for f in ("psd_rot", "psd_trans"):
            v = getattr(self, f)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ValueError(f"MotionPrior.{f}: must be a finite number > 0 (or None: from the data), got {v}")
        if self.psd is not None:
            q = np.asarray(self.psd, dtype=float)
            if q.shape != (6,) or not np.all(np.isfinite(q) & (q > 0)):
                raise ValueError(f"MotionPrior.psd: expected 6 finite values > 0, got {self.psd}")
            object.__setattr__(self, "psd", tuple(float(x) for x in q))
        for f in ("rw_rot", "rw_trans", "min_dt_s"):
            v = getattr(self, f)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"MotionPrior.{f}: must be a finite number > 0, got {v}")

    @property
    def has_psd(self) -> bool:
        return self.psd is not None or (self.psd_rot is not None and self.psd_trans is not None)

    @property
    def q(self) -> np.ndarray:
        """WNOA power spectral density per axis (6,), [omega, v] order."""
        if self.psd is not None:
            return np.array(self.psd)
        if not self.has_psd:
            raise ValueError("MotionPrior: the WNOA power spectral density is not set (psd_rot, psd_trans)")
        return np.array([self.psd_rot] * 3 + [self.psd_trans] * 3, dtype=float)

    def with_psd(self, q) -> "MotionPrior":
        """This prior with the WNOA PSD set per axis."""
        return replace(self, psd=tuple(float(x) for x in np.asarray(q, dtype=float).reshape(6)))

    def between_sigmas(self, dt_s: float) -> np.ndarray:
        """Random-walk standard deviations for a step dt: [rw_rot]*3 + [rw_trans]*3 times sqrt(dt)."""
        s = np.sqrt(max(float(dt_s), self.min_dt_s))
        return np.array([self.rw_rot * s] * 3 + [self.rw_trans * s] * 3)


def between_factor(k0: int, k1: int, dt_s: float, prior: MotionPrior) -> gtsam.BetweenFactorPose3:
    """Zero-mean random-walk factor between pose keys k0 and k1 (C++, no Python callback)."""
    return gtsam.BetweenFactorPose3(k0, k1, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(prior.between_sigmas(dt_s)))


def wnoa_factor(k0: int, k1: int, t0_s: float, t1_s: float, q) -> gtsam.WnoaMotionFactorPose3:
    """WNOA factor between samples k0 and k1 (keys pose_key/twist_key) taken at t0 < t1."""
    return gtsam.WnoaMotionFactorPose3(gtsam.StateData(pose_key(k0), twist_key(k0), float(t0_s)),
                                       gtsam.StateData(pose_key(k1), twist_key(k1), float(t1_s)),
                                       np.asarray(q, dtype=float))


def wnoa_covariance(dt_s: float, q) -> np.ndarray:
    """Q(dt) = [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) diag(q) (12, 12), the WNOA factor's covariance."""
    dt = float(dt_s)
    Qc = np.diag(np.asarray(q, dtype=float))
    return np.block([[dt**3 / 3 * Qc, dt**2 / 2 * Qc], [dt**2 / 2 * Qc, dt * Qc]])


def motion_factors(t: np.ndarray, prior: MotionPrior, k0: int = 0, q=None) -> gtsam.NonlinearFactorGraph:
    """All motion-prior factors of samples k0 .. k0+N-1 taken at times t (N,).

    ``q``: WNOA PSD, (6,) or per interval (N-1, 6) (e.g. ``PsdEstimate.q_intervals(t)``);
    default ``prior.q``. Time steps below ``prior.min_dt_s`` are treated as that step (WNOA:
    the factor's times are spread accordingly, so Q stays positive definite)."""
    t = np.asarray(t, dtype=float)
    g = gtsam.NonlinearFactorGraph()
    dt = np.maximum(np.diff(t), prior.min_dt_s)
    if prior.model == "random_walk":
        for k, d in enumerate(dt):
            g.add(between_factor(pose_key(k0 + k), pose_key(k0 + k + 1), d, prior))
        return g
    Q = np.asarray(prior.q if q is None else q, dtype=float)
    Q = np.broadcast_to(Q, (dt.size, 6)) if Q.ndim == 1 else Q
    if Q.shape != (dt.size, 6) or not np.all(np.isfinite(Q) & (Q > 0)):
        raise ValueError(f"q: expected 6 or ({dt.size}, 6) finite values > 0, got shape {Q.shape}")
    tt = t[0] + np.concatenate([[0.0], np.cumsum(dt)]) if t.size else t
    Q = np.ascontiguousarray(Q, dtype=float)
    states = [gtsam.StateData(pose_key(k0 + k), twist_key(k0 + k), float(tt[k])) for k in range(t.size)]
    for k in range(dt.size):
        g.add(gtsam.WnoaMotionFactorPose3(states[k], states[k + 1], Q[k]))
    return g


def initial_twists(world_T_platform: np.ndarray, t: np.ndarray, min_dt_s: float = 1e-6) -> np.ndarray:
    """Body twists [omega, v] (N, 6) from finite differences of poses (N, 4, 4): the mean of
    the forward and backward Log(T_k^-1 T_k+1)/dt (one-sided at the ends); zero for N = 1."""
    M = np.asarray(world_T_platform, dtype=float)
    N = M.shape[0]
    out = np.zeros((N, 6))
    if N < 2:
        return out
    dt = np.maximum(np.diff(np.asarray(t, dtype=float)), min_dt_s)
    R0T = M[:-1, :3, :3].transpose(0, 2, 1)
    rel_R = R0T @ M[1:, :3, :3]
    rel_p = np.einsum("nij,nj->ni", R0T, M[1:, :3, 3] - M[:-1, :3, 3])
    fwd = se3_log(rel_R, rel_p) / dt[:, None]
    out[0], out[-1] = fwd[0], fwd[-1]
    out[1:-1] = 0.5 * (fwd[:-1] + fwd[1:])
    return out
