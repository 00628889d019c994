"""Tension distribution of a robot with as many or more cables than degrees of freedom (n >= 6).

With n = 6 the equilibrium W tau + w_g = 0 (SPEC section 6) fixes the tensions. With n > 6 (a
redundant suspended robot such as CoGiRo, or a fully constrained one such as IPAnema 1) it
leaves n - 6 internal forces free: the distribution chosen is the one closest to the middle of
the tension limits, tau_m = (tau_min + tau_max) / 2, with every tension inside the limits when
that is possible (Pott's improved closed-form method: A. Pott, "An improved force distribution
algorithm for over-constrained cable-driven parallel robots", Computational Kinematics 2014):

    tau = tau_m + W^+ (-w_g - W tau_m);

a tension outside the limits is fixed at the limit it crosses most and the others are solved
again, while at least 6 cables remain free. Where no distribution inside the limits exists, the
closest-to-the-middle one is returned and ``feasible`` says so (the pose is outside the wrench-
feasible workspace; the simulator reports it, as it reports slack cables of a 4-cable robot).
"""

from __future__ import annotations

import numpy as np

__all__ = ["distribute_tensions", "GRAVITY_MPS2"]

GRAVITY_MPS2 = np.array([0.0, 0.0, -9.81])  # SPEC section 1: z up


def _closed_form(W: np.ndarray, w: np.ndarray, tau_m: np.ndarray) -> np.ndarray:
    """tau = tau_m + W^+ (w - W tau_m) for a batch: W (N, 6, k), w (N, 6), tau_m (k,)."""
    rhs = w - W @ tau_m
    return tau_m + (np.linalg.pinv(W) @ rhs[..., None])[..., 0]


def distribute_tensions(W, wrench, tension_min_n: float, tension_max_n: float, tol_n: float = 1e-6):
    """Tensions (N, n) with W tau = ``wrench`` (N, 6) (for statics: -w_g) and a ``feasible`` (N,)
    mask (every tension inside [tension_min_n, tension_max_n] and the equilibrium met to
    ``tol_n``). W: (N, 6, n) wrench matrices, n >= 6."""
    W = np.asarray(W, dtype=float)
    w = np.asarray(wrench, dtype=float)
    N, _, n = W.shape
    if n < 6:
        raise ValueError(f"distribute_tensions: needs n >= 6 cables, got {n}")
    lo, hi = float(tension_min_n), float(tension_max_n)
    tau = np.full((N, n), np.nan)
    finite = np.isfinite(W).all(axis=(1, 2)) & np.isfinite(w).all(axis=1)
    if finite.any():
        tau[finite] = _closed_form(W[finite], w[finite], np.full(n, 0.5 * (lo + hi)))
    outside = finite & ((tau < lo - tol_n) | (tau > hi + tol_n)).any(axis=1)
    for k in np.flatnonzero(outside) if n > 6 else ():
        tau[k] = _improved(W[k], w[k], lo, hi, tol_n, tau[k])
    resid = np.linalg.norm(np.einsum("nij,nj->ni", W, np.nan_to_num(tau)) - w, axis=1)
    with np.errstate(invalid="ignore"):
        inside = ((tau >= lo - tol_n) & (tau <= hi + tol_n)).all(axis=1)
    scale = max(1.0, hi)
    return tau, finite & inside & (resid <= 1e-9 * scale * n)


def _improved(W: np.ndarray, w: np.ndarray, lo: float, hi: float, tol_n: float, first: np.ndarray) -> np.ndarray:
    """One sample: fix the worst violated tension at its limit, solve the rest, repeat."""
    n = W.shape[1]
    fixed = np.full(n, np.nan)
    free = np.ones(n, dtype=bool)
    tau = first.copy()
    while free.sum() > 6:
        t_free = tau[free]
        viol = np.maximum(lo - t_free, t_free - hi)
        j = int(np.argmax(viol))
        if viol[j] <= tol_n:
            break
        idx = np.flatnonzero(free)[j]
        fixed[idx] = lo if t_free[j] < lo else hi
        free[idx] = False
        rest = w - W[:, ~free] @ fixed[~free]
        sol = _closed_form(W[None][:, :, free], rest[None], np.full(int(free.sum()), 0.5 * (lo + hi)))[0]
        tau = np.where(free, 0.0, fixed)
        tau[free] = sol
    inside = ((tau >= lo - tol_n) & (tau <= hi + tol_n)).all()
    return tau if inside else first
