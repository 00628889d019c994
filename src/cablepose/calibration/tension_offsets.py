"""Load-cell offsets from quasi-static rows: the wrench balance pins them when the poses are known
(issue 21, item 3; a standalone estimator, not yet a group of the calibration vector).

With the readings y_k = tau_k + o (``[tensions]`` convention: reading = tension + offset, the
stream's delay and filter compensated by :func:`cablepose.models.tension_balance.tension_stream`
with no declared offsets), the balance of SPEC section 6 at a known pose is linear in o:

    W_k (y_k - o) + w_g,k = e_k,   e_k ~ N(0, Sigma_k)   (the tension rows' covariance)

The platform's mass and centre of mass are not exact: a mass error dm adds dm [g; (R r_G) x g]
and a centre-of-mass error dc adds m (R dc) x g, the same in every row. They are solved with
the offsets as nuisance unknowns (4 more: dm and dc), so that a constant model bias is not read
as offsets; the std of o is that of the joint linear least squares, (A^T A)^-1 on the
whitened rows, scaled by the reduced chi-square when it is above 1.

Held out: the rows are split into alternating blocks of ``block_s`` seconds; the offsets fitted
on one fold must lower the whitened balance of the other fold (mean chi-square per row, both
ways) by ``HELDOUT_GAIN`` (5%) and one offset must be beyond 3 std, else they are refused
(``accepted`` False, the reason in ``note``). Measured on 537 equilibria of the eq. 18 path
(0.5 N readings, poses off by 3 mm / 0.3 deg, the estimator's mass +2% and centre of mass 5 mm
off, 3 seeds): offsets of 1.5-3 N recovered within 0.35 N (within 3 std; the held-out chi-square
per row 9.8-10.2 -> 6.1-6.6, accepted) and the mass and centre-of-mass errors found as the
nuisance corrections (-0.28 kg, -3 / -4 mm); with no offsets the held-out figure does not move
(6.08 -> 6.08) and they are refused. With the poses of per-sample DK (sli) on the simulator's
`realistic` quasi-static and driven logs (their tilt is off by about 1 deg per row) the
chi-square per row is 85-111: the offsets would absorb the tilt error (8.9 N found for 3 N), so
they are refused (``CONSISTENT_CHI2``). It needs poses better than the readings' own (motion
capture, or a joint solve with the tension rows, not built). Use quasi-static rows
(a platform at rest or slow: the balance has no inertial term) and poses known better than the
tension balance's own noise (below).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.statics import GRAVITY_MPS2
from cablepose.models.tension_balance import tension_balance, tension_std, tension_stream

__all__ = ["TensionOffsets", "estimate_tension_offsets", "HELDOUT_GAIN", "CONSISTENT_CHI2"]

#: the held-out chi-square per row must fall by this share, and one offset be beyond 3 std
HELDOUT_GAIN = 0.05
#: ... and stay at most this (6 rows: 6 when the balance's noise is right), else the poses or
#: the mass model do not fit the balance and the offsets would absorb it
CONSISTENT_CHI2 = 12.0


@dataclass(frozen=True)
class TensionOffsets:
    """Estimated load-cell offsets (n,) N and their std, the nuisance mass (kg) and centre-of-mass
    (3,) m corrections, the held-out chi-square per row without / with the offsets (the two folds
    averaged), the rows used, and whether the held-out test accepts them."""

    offsets_n: np.ndarray
    std_n: np.ndarray
    mass_correction_kg: float
    com_correction_m: np.ndarray
    heldout_chi2: tuple[float, float]
    rows: int
    accepted: bool
    note: str


def _system(robot: Robot, R, p, Y, s):
    """Whitened rows of the linear problem in [o (n), dm, dc (3)]: A (K*6, n+4), b (K*6,)."""
    n = robot.n_cables
    tb = tension_balance(robot, R, p, Y, s, jacobians=False)
    ok = tb.valid
    Wh = tb.whitening[ok]
    e = tb.wrench[ok]  # W y + w_g at the model's mass
    # W from the balance's linearity in tau: W e_i = balance(tau = e_i) - balance(0)
    zero = tension_balance(robot, R[ok], p[ok], np.zeros((int(ok.sum()), n)), s, jacobians=False,
                           whitening=Wh).wrench
    W = np.stack([tension_balance(robot, R[ok], p[ok], np.eye(n)[i][None].repeat(int(ok.sum()), 0), s,
                                  jacobians=False, whitening=Wh).wrench - zero for i in range(n)], axis=2)
    g = GRAVITY_MPS2
    rG = R[ok] @ robot.center_of_mass_m
    u = np.concatenate([np.broadcast_to(g, rG.shape), np.cross(rG, g)], axis=1)  # d/dm
    # d/dc (body-frame CoM shift): moment m (R dc) x g = -m [g]x R dc
    gx = np.array([[0.0, -g[2], g[1]], [g[2], 0.0, -g[0]], [-g[1], g[0], 0.0]])
    dC = np.zeros((int(ok.sum()), 6, 3))
    dC[:, 3:] = -robot.mass_kg * gx @ R[ok]
    # e(o, dm, dc) = e - W o + u dm + dC dc = 0  ->  [W, -u, -dC] x = e
    M = np.concatenate([W, -u[:, :, None], -dC], axis=2)
    A = np.einsum("krs,ksj->krj", Wh, M).reshape(-1, n + 4)
    b = np.einsum("krs,ks->kr", Wh, e).reshape(-1)
    return A, b, ok


def _chi2(A, b, x):
    r = A @ x - b
    return float(r @ r) / max(1, b.size // 6)


def estimate_tension_offsets(robot: Robot, t, tensions_raw_n, xyz_rpy, block_s: float = 20.0) -> TensionOffsets:
    """Load-cell offsets (module docstring) from the raw readings ``tensions_raw_n`` (N, n) at
    the row times ``t`` and the rows' poses ``xyz_rpy`` (N, 6; NaN rows skipped)."""
    t = np.asarray(t, dtype=float)
    X = np.asarray(xyz_rpy, dtype=float)
    n = robot.n_cables
    bare = dataclasses.replace(robot, tension_offsets_n=None)
    Y, s = tension_stream(bare, t, np.asarray(tensions_raw_n, dtype=float))
    keep = np.isfinite(X).all(axis=1) & np.isfinite(Y).all(axis=1)
    nan = np.full(n, np.nan)
    if keep.sum() < 4:
        return TensionOffsets(nan, nan, np.nan, np.full(3, np.nan), (np.nan, np.nan), int(keep.sum()), False,
                              "fewer than 4 rows with a pose and every tension")
    R, p = rotation_from_rpy(X[keep, 3:]), X[keep, :3]
    A, b, ok = _system(bare, R, p, Y[keep], s if s is not None else tension_std(robot))
    tk = t[keep][ok]
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    dof = max(1, b.size - A.shape[1])
    red = float(((A @ x - b) ** 2).sum()) / dof
    cov = np.linalg.pinv(A.T @ A) * max(1.0, red)
    std = np.sqrt(np.diag(cov))[:n]
    fold = (np.floor((tk - tk[0]) / block_s).astype(int) % 2).repeat(6)
    chi = []
    for f in (0, 1):
        tr, te = fold == f, fold != f
        if tr.sum() < A.shape[1] * 2 or not te.any():
            continue
        xf, *_ = np.linalg.lstsq(A[tr], b[tr], rcond=None)
        x0, *_ = np.linalg.lstsq(A[tr][:, n:], b[tr], rcond=None)  # the nuisance part alone
        chi.append((_chi2(A[te][:, n:], b[te], x0), _chi2(A[te], b[te], xf)))
    if not chi:
        return TensionOffsets(x[:n], std, float(x[n]), x[n + 1:], (np.nan, np.nan), int(ok.sum()), False,
                              f"too few rows for two folds of {block_s:g} s")
    c0, c1 = (float(np.mean([c[0] for c in chi])), float(np.mean([c[1] for c in chi])))
    gain = c1 < (1.0 - HELDOUT_GAIN) * c0
    big = bool(np.any(np.abs(x[:n]) > 3.0 * std))
    consistent = c1 <= CONSISTENT_CHI2
    accepted = gain and big and consistent
    why = ("" if accepted else
           f"; refused (the balance at these poses is not consistent: chi-square per row {c1:.3g} > "
           f"{CONSISTENT_CHI2:g}, the poses or the mass model are off)" if not consistent else
           f"; refused (held-out gain below {HELDOUT_GAIN:.0%})" if not gain else "; refused (no offset beyond 3 std)")
    note = f"held out: chi-square per row {c0:.3g} -> {c1:.3g} with the offsets" + why
    return TensionOffsets(x[:n], std, float(x[n]), x[n + 1:], (c0, c1), int(ok.sum()), accepted, note)
