"""The load-cell stream's delay from a moving log: the Newton-Euler balance with the measured tensions (issue 21, item 3).

The ``tensions`` calibration group's second part (the first, :mod:`cablepose.calibration.tension_offsets`,
is the load cells' offsets from the quasi-static rows). The rows that time the tension stream are
the moving ones: on a swing the tensions change by tens of newtons per 100 ms, so a delay of
10 ms is newtons of misfit.

Model (the robot file's ``[tensions]`` convention): reading_i(t) = F_fc[tau_i](t - d) + o_i +
noise, F_fc the declared first-order filter. For a candidate delay d the readings go through the
same compensation the tension rows use (:func:`cablepose.models.tension_balance.tension_stream`
with ``delay_s`` = d: read at t + d, the filter inverted), and the tensions x(t; d) must balance
the Newton-Euler wrench of the smoother's poses (SPEC section 6 with the inertial terms of
:mod:`cablepose.models.dynamics`):

    e(t; d) = W(zeta) x(t; d) + m [g - a_G; (R r_G) x (g - a_G)] - [0; R (I_G alpha + omega x I_G omega)]

(forces in N, moments about P in N m; :func:`newton_euler_rows`). The accelerations are the
dynamics factor's midpoint kinematics (:func:`cablepose.models.dynamics.accelerations`) between
twists ``TWIST_SPAN_S`` before and after, the twists central differences of the poses
(:func:`pose_twists`; the smoother's own twists gave a 2.7 ms timing bias on a simulated swing,
its poses' differences 1-2.5 ms). The wrench balance is used rather than per-cable predicted
tensions: with n = 4 < 6 cables the least-squares tensions of a pose amplify its error (20-40 N
of median error on a simulated swing at the smoother's states, against 17 N of tension swing),
while the balance carries the same timing information with each error where it arises. The
offsets o, a mass error and a platform-frame centre-of-mass error are nuisance unknowns (linear
in e), eliminated by least squares at every d (variable projection). e and the nuisance columns
are averaged over a centred window of ``WINDOW_S`` (zero phase: it removes the differentiated
pose noise and adds no delay), and whitened by their fitted 6 x 6 covariance.

Estimate: the profile cost over the candidate delays ``DELAY_GRID_S`` (every 2.5 ms), then
Gauss-Newton on d with the numerical derivative of the profile residuals. Its std is the
sandwich of the held-out blocks' scores (the residuals are correlated over the swing's period:
the least-squares std counts each row as independent), at least the least-squares std, with half
the two folds' disagreement in quadrature, at least :data:`DELAY_STD_FLOOR_S`, and at least the
timing resolution s mean|x'| / mean(x'^2) (s the compensated readings' std, x' the windowed
tensions' rate over the rows used): the shift of d that a model error of one reading's std
following the tension rate would cause. The model error does not average out (a drifting pose
error, the cables' own dynamics): on a simulated quasi-static log with taut cables (tension rates
of 1 N/s) the fit preferred 145 +- 0.3 ms for a true 0, with held-out t = 4-6, while the
resolution is 540 ms (swings: 1.3 ms, driven logs: 7.6 ms); beyond the prior std
(:data:`DELAY_PRIOR_STD_S`) the group is refused before the held-out check ("the tensions hardly
move").

The rules every calibration group uses here (:mod:`cablepose.calibration.selfcal`): the delay of
one fold (interleaved time blocks) must lower the other fold's whitened cost (counted per window
of rows) in both folds, by more than 1 in total, with t >= :data:`MIN_GAIN_T` over the held-out
blocks; the folds agree within 3 std; the estimate differs from the declared delay beyond its std
(chi-square, 1 dof, p = :data:`PRIOR_SIGNIFICANCE`, prior std :data:`DELAY_PRIOR_STD_S`); an
estimate at the grid's edge is refused. Quasi-static samples (rows farther apart than
``QUASI_STATIC_SPACING_S``) are refused before any fit: nothing moves between them. The filter's
bandwidth stays the declared one: the data do not determine it (the inverse filter amplifies the
readings' noise, so with the delay free a higher bandwidth than the true 4 Hz fitted a simulated
swing better), and an undeclared filter's lag goes into the delay (29-33 ms for 4 Hz).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cablepose.models.dynamics import accelerations
from cablepose.models.lie import so3_log
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.statics import GRAVITY_MPS2, wrench_matrix
from cablepose.models.tension_balance import tension_stream
from cablepose.solvers.slack import SUSPECT_FACTOR

__all__ = ["TensionDelayCalibration", "calibrate_tension_delay", "newton_euler_rows", "pose_twists",
           "DELAY_GRID_S", "DELAY_PRIOR_STD_S", "DELAY_STD_FLOOR_S", "MIN_GAIN_T", "PRIOR_SIGNIFICANCE"]

#: candidate total delays (s) of the tension stream against the length encoders (a load cell's
#: bus delay is milliseconds to tens of milliseconds; negative: the encoders lag)
DELAY_GRID_S = np.arange(-0.05, 0.1501, 0.0025)
#: prior std (s) of the declared delay (the other streams' delay groups' prior, ``imu_delay``)
DELAY_PRIOR_STD_S = 0.05
#: the self-calibration's significance rules (``selfcal.MIN_GAIN_T``, ``selfcal.PRIOR_SIGNIFICANCE``)
MIN_GAIN_T = 2.5
PRIOR_SIGNIFICANCE = 0.01
#: rows farther apart than this (s) are quasi-static samples: no motion to time the stream by
QUASI_STATIC_SPACING_S = 0.05
#: rows with a reading below this multiple of ``slack_tension_n`` are left out (the slack
#: rule's suspected slack: the cable's straight-line direction may not hold)
SLACK_MARGIN = SUSPECT_FACTOR
#: the twists' central differences span +-this (s), and the accelerations' differences of the
#: twists the same (so that a 100 Hz and a 1 kHz log see the same differentiator)
TWIST_SPAN_S = 0.01
#: the Newton-Euler residuals are averaged over this centred window (s) before they are compared
#: (zero phase: no delay of its own; it removes the twice-differentiated pose noise)
WINDOW_S = 0.1
#: the std's floor (s), used in the significance test too: the accelerations of the smoother's
#: states carry a timing error of their own. Measured on simulated logs with a known delay
#: (``experiments/physics_factors.py --tension-calibration --delays``): 2.3-2.7 ms early on 100 Hz
#: swings (0.1-0.2 ms at the true poses), 2.7-4.3 ms early on driven 100 Hz logs, 1.6 ms late on
#: 1 kHz swings; the least-squares and block-sandwich std are 0.1-0.5 ms
DELAY_STD_FLOOR_S = 0.002
#: the cost is evaluated on rows this far apart (s)
ROW_STRIDE_S = 0.01


@dataclass(frozen=True, eq=False)
class TensionDelayCalibration:
    """The tension stream's delay (:func:`calibrate_tension_delay`): ``delay_s`` the estimate
    (total delay, reading(t) = filtered tension(t - delay)), ``std_s`` its std, ``prior_s`` /
    ``prior_std_s`` the declared delay and its prior std, ``applied`` whether every rule passed,
    ``reason`` the one-line why; ``heldout_gain`` (whitened cost, both folds), its ``heldout_t``,
    ``prior_chi2`` / ``prior_chi2_needed``, ``rows`` used, ``fold_values``, ``ls_std_s`` (the
    least-squares std), ``resolution_s`` (the timing resolution, module docstring), ``nuisance``
    (the offsets, mass and centre-of-mass corrections)."""

    delay_s: float
    std_s: float
    prior_s: float
    prior_std_s: float
    applied: bool
    reason: str
    heldout_gain: float = float("nan")
    heldout_gain_folds: tuple = (float("nan"), float("nan"))
    heldout_t: float = float("nan")
    prior_chi2: float = float("nan")
    prior_chi2_needed: float = float("nan")
    rows: int = 0
    fold_values: tuple = ()
    ls_std_s: float = float("nan")
    resolution_s: float = float("nan")
    nuisance: dict = field(default_factory=dict)

    def value(self) -> float:
        """The delay to use: the estimate when applied, else the declared one."""
        return float(self.delay_s if self.applied else self.prior_s)

    def line(self) -> str:
        gain = "" if not np.isfinite(self.heldout_gain) else f"held-out gain {self.heldout_gain:+.4g}; "
        return f"  {'tension_delay':13s} {'applied' if self.applied else 'NOT applied'}: {gain}{self.reason}"


def pose_twists(t, xyz_rpy, half_span_s: float = TWIST_SPAN_S) -> np.ndarray:
    """(N, 6) body twists [omega, v] at the rows from the poses alone: central differences over
    +-``half_span_s`` (at least one row), omega from Log(R_(k-h)^T R_(k+h)), v = R_k^T
    (p_(k+h) - p_(k-h)) / (t_(k+h) - t_(k-h)); NaN where a pose is missing."""
    t = np.asarray(t, dtype=float)
    X = np.asarray(xyz_rpy, dtype=float).reshape(-1, 6)
    N = X.shape[0]
    V = np.full((N, 6), np.nan)
    if N < 3:
        return V
    dt = float(np.median(np.diff(t)))
    h = max(1, int(round(half_span_s / dt)))
    k = np.arange(N)
    lo, hi = np.clip(k - h, 0, N - 1), np.clip(k + h, 0, N - 1)
    span = t[hi] - t[lo]
    R = rotation_from_rpy(np.nan_to_num(X[:, 3:]))
    with np.errstate(invalid="ignore", divide="ignore"):
        w = so3_log(np.einsum("nji,njk->nik", R[lo], R[hi])) / span[:, None]
        v = np.einsum("nji,nj->ni", R, X[hi, :3] - X[lo, :3]) / span[:, None]
    ok = np.isfinite(X).all(axis=1)
    ok = ok & ok[lo] & ok[hi] & (span > 0)
    V[ok] = np.concatenate([w, v], axis=1)[ok]
    return V


def newton_euler_rows(robot: Robot, t, xyz_rpy, twist_body=None):
    """The Newton-Euler wrench balance's parts at every row (module docstring): the wrench matrix
    W (N, 6, n), the wrench the cables must balance w (N, 6) (gravity less the inertial terms,
    so that W tau + w = 0) and the nuisance columns (N, 6, n + 4): the offsets (-W), the mass
    ([g - a_G; (R r_G) x (g - a_G)]) and the platform-frame centre of mass (3). Accelerations:
    :func:`cablepose.models.dynamics.accelerations` between the twists ``TWIST_SPAN_S`` before
    and after (default twists: :func:`pose_twists`). NaN where a part is missing."""
    t = np.asarray(t, dtype=float)
    X = np.asarray(xyz_rpy, dtype=float).reshape(-1, 6)
    N = X.shape[0]
    V = pose_twists(t, X) if twist_body is None else np.asarray(twist_body, dtype=float).reshape(-1, 6)
    dt = float(np.median(np.diff(t))) if N > 1 else 1.0
    h = max(1, int(round(TWIST_SPAN_S / dt)))
    k = np.arange(N)
    lo, hi = np.clip(k - h, 0, N - 1), np.clip(k + h, 0, N - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        _, _, aG_b, tq_b = accelerations(robot, V[lo], V[hi], np.maximum(t[hi] - t[lo], 1e-12))
        R = rotation_from_rpy(np.nan_to_num(X[:, 3:]))
        m = robot.mass_kg
        ga = GRAVITY_MPS2[None] - np.einsum("nij,nj->ni", R, aG_b)
        rG = R @ robot.center_of_mass_m
        w = np.concatenate([m * ga, np.cross(rG, m * ga) - np.einsum("nij,nj->ni", R, tq_b)], axis=1)
        W, valid = wrench_matrix(robot, R, np.nan_to_num(X[:, :3]))
        u = np.concatenate([ga, np.cross(rG, ga)], axis=1)
        gx = np.zeros((N, 3, 3))
        gx[:, 0, 1], gx[:, 0, 2], gx[:, 1, 2] = -ga[:, 2], ga[:, 1], -ga[:, 0]
        gx = gx - gx.transpose(0, 2, 1)
        C = np.zeros((N, 6, 3))
        C[:, 3:] = -m * gx @ R  # m (R dc) x (g - a_G) = -m [g - a_G]x R dc
        M = np.concatenate([-W, u[:, :, None], C], axis=2)
    ok = valid & np.isfinite(X).all(axis=1) & (np.isfinite(V[lo]).all(axis=1) & np.isfinite(V[hi]).all(axis=1))
    ok &= np.isfinite(w).all(axis=1) & np.isfinite(M).all(axis=(1, 2))
    w[~ok] = np.nan
    return W, w, M, ok


def _window_mean(x: np.ndarray, ok: np.ndarray, size: int):
    """Centred moving mean over ``size`` rows (axis 0) and the rows whose whole window is ``ok``."""
    if size <= 1:
        return np.where(ok.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0), ok
    from scipy.ndimage import uniform_filter1d

    z = np.where(ok.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0)
    full = uniform_filter1d(ok.astype(float), size, axis=0, mode="constant") > 1.0 - 1e-9
    return uniform_filter1d(z, size, axis=0, mode="constant"), full


class _Profile:
    """The whitened Newton-Euler residuals of the compensated tension stream at a delay d, with
    the nuisance (offsets, mass, centre of mass) eliminated by least squares on a row subset."""

    def __init__(self, robot: Robot, t, raw, W, w, M, ok, window: int):
        self.robot, self.t, self.raw, self.W, self.w, self.ok, self.window = robot, t, raw, W, w, ok, window
        Mw, self.M_ok = _window_mean(M, ok, window)
        self.M = Mw
        self._cache: dict = {}
        self.set_whitening(np.eye(6))

    def rows_e(self, d):
        """(N, 6) the windowed residual at the nuisance's zero, and (N,) its rows."""
        key = round(float(d), 12)
        if key not in self._cache:
            r = replace(self.robot, tension_delay_s=float(d), tension_offsets_n=None)
            x, _ = tension_stream(r, self.t, self.raw)
            e = np.einsum("nrj,nj->nr", self.W, np.nan_to_num(x)) + np.nan_to_num(self.w)
            okd = self.ok & np.isfinite(x).all(axis=1)
            self._cache[key] = _window_mean(e, okd, self.window)
        return self._cache[key]

    def set_whitening(self, L) -> None:
        self.L = np.asarray(L, dtype=float)
        self._proj: dict = {}

    def _qr(self, rows):
        """The whitened nuisance columns on ``rows`` and their thin QR (they do not depend on d)."""
        key = (rows.size, hash(rows.tobytes()))
        if key not in self._proj:
            A = np.einsum("rs,nsj->nrj", self.L, self.M[rows]).reshape(-1, self.M.shape[2])
            Q, R = np.linalg.qr(A)
            self._proj[key] = (A, Q, R)
        return self._proj[key]

    def fit(self, d, rows):
        """The nuisance (offsets, mass, centre of mass) at the delay ``d`` on ``rows``."""
        _, Q, R = self._qr(rows)
        b = (self.rows_e(d)[0][rows] @ self.L.T).reshape(-1)
        return np.linalg.lstsq(R, -(Q.T @ b), rcond=None)[0]

    def residual(self, d, rows, coef=None):
        """(K, 6) whitened residuals on ``rows`` (nuisance fitted there unless ``coef`` given)."""
        A, Q, R = self._qr(rows)
        b = (self.rows_e(d)[0][rows] @ self.L.T).reshape(-1)
        r = b - Q @ (Q.T @ b) if coef is None else b + A @ coef
        return r.reshape(-1, 6)


def _grid_min(prof: _Profile, rows, grid):
    cost = np.array([float((prof.residual(d, rows) ** 2).sum()) for d in grid])
    return int(np.argmin(cost)), cost


def _refine(prof: _Profile, d0: float, rows, h: float = 1e-3, iterations: int = 8):
    """Gauss-Newton on d from ``d0`` (numerical derivative of the profile residuals): (d, J (K, 6)
    and r (K, 6), whitened)."""
    d = float(d0)
    for _ in range(iterations):
        r = prof.residual(d, rows)
        J = (prof.residual(d + h, rows) - prof.residual(d - h, rows)) / (2.0 * h)
        JJ = float((J * J).sum())
        if not JJ > 0:
            break
        step = float(np.clip(-float((J * r).sum()) / JJ, -0.005, 0.005))
        d += step
        if abs(step) < 1e-6:
            break
    r = prof.residual(d, rows)
    J = (prof.residual(d + h, rows) - prof.residual(d - h, rows)) / (2.0 * h)
    return d, J, r


def calibrate_tension_delay(robot: Robot, t, tensions_raw_n, xyz_rpy, *, twist_body=None, block_s=None,
                            prior_s=None, prior_std_s=None, grid_s=None) -> TensionDelayCalibration:
    """The tension stream's delay (module docstring) from the raw load-cell readings
    ``tensions_raw_n`` (N, n) at the row times ``t`` and the smoother's poses ``xyz_rpy`` (N, 6)
    (NaN rows skipped; ``twist_body``: body twists to use instead of the poses' central
    differences). The declared filter (``[tensions] filter_hz``) is compensated as the tension
    rows do; ``prior_s``: the declared delay (default the robot file's ``[tensions] delay_s``),
    ``prior_std_s`` default :data:`DELAY_PRIOR_STD_S`; ``block_s``: the held-out blocks (default
    the log's duration / 16, at least 1 s)."""
    from scipy.special import chdtri

    t = np.asarray(t, dtype=float)
    prior = float(robot.tension_delay_s if prior_s is None else prior_s)
    pstd = float(DELAY_PRIOR_STD_S if prior_std_s is None else prior_std_s)
    grid = np.asarray(DELAY_GRID_S if grid_s is None else grid_s, dtype=float)
    nan = float("nan")

    def refuse(reason, **kw):
        return TensionDelayCalibration(kw.pop("d", nan), kw.pop("std", nan), prior, pstd, False, reason, **kw)

    if tensions_raw_n is None:
        return refuse("the log has no measured tensions (tau1..n)")
    N = t.size
    if N < 20:
        return refuse(f"too few rows ({N}) to time the tension stream")
    dt = float(np.median(np.diff(t)))
    if dt > QUASI_STATIC_SPACING_S:
        return refuse(f"quasi-static samples ({dt:.3g} s apart): nothing moves between rows to time the tension "
                      f"stream by")
    raw = np.array(tensions_raw_n, dtype=float)
    W, w, M, ok = newton_euler_rows(robot, t, xyz_rpy, twist_body)
    # taut cables only (a suspected slack cable may leave its straight-line direction)
    with np.errstate(invalid="ignore"):
        ok = ok & np.isfinite(raw).all(axis=1) & (np.nanmin(raw, axis=1) > SLACK_MARGIN * robot.slack_tension_n)
    window = max(1, int(round(WINDOW_S / dt)))
    prof = _Profile(robot, t, raw, W, w, M, ok, window)
    margin = max(float(grid.max()), -float(grid.min()), 0.0) + 0.5 * WINDOW_S + TWIST_SPAN_S
    inside = (t >= t[0] + margin) & (t <= t[-1] - margin)
    rows = np.flatnonzero(inside & prof.M_ok & prof.rows_e(prior)[1])
    duration = float(t[-1] - t[0])
    block = float(block_s) if block_s else max(1.0, duration / 16.0)
    blk = np.floor((t[rows] - t[0]) / block).astype(np.int64)
    if rows.size < 100 or np.unique(blk).size < 6:
        return refuse(f"too few moving rows with taut cables ({rows.size} in {np.unique(blk).size} blocks of "
                      f"{block:.3g} s)", rows=int(rows.size))
    # every candidate's rows: the ones the whole grid reaches, every ROW_STRIDE_S (the windowed
    # rows between carry nothing more)
    for d in grid:
        rows = rows[prof.rows_e(d)[1][rows]]
    stride = max(1, int(round(ROW_STRIDE_S / dt)))
    rows = rows[::stride]
    per_window = max(1.0, window / stride)
    blk = np.floor((t[rows] - t[0]) / block).astype(np.int64)
    # the timing resolution: how far a model error of one reading's std that follows the tension
    # rate would move the delay (quasi-static motion: the rate is small, the resolution coarse)
    x0, s_x = tension_stream(replace(robot, tension_offsets_n=None), t, raw)
    xw, _ = _window_mean(np.nan_to_num(x0), np.isfinite(x0).all(axis=1), window)
    rate = np.gradient(xw, t, axis=0)[rows]
    resolution = float(np.mean(s_x) * np.mean(np.abs(rate)) / max(float(np.mean(rate * rate)), 1e-300))
    if not resolution <= DELAY_PRIOR_STD_S:
        return refuse(f"the tensions hardly move ({np.sqrt(np.mean(rate * rate)):.3g} N/s RMS): a model error of one "
                      f"reading's std would shift the delay by {resolution * 1e3:.3g} ms, beyond its prior std "
                      f"{DELAY_PRIOR_STD_S * 1e3:g} ms", rows=int(rows.size))
    # the whitening: the residuals' covariance (6 x 6) at the best grid point, one refit
    k0, _ = _grid_min(prof, rows, grid)
    for _ in range(2):
        S = np.cov(np.linalg.solve(prof.L, prof.residual(grid[k0], rows).T))  # unwhitened residuals
        prof.set_whitening(np.linalg.inv(np.linalg.cholesky(S + 1e-12 * np.trace(S) * np.eye(6))))
        k0, cost = _grid_min(prof, rows, grid)
    d, J, r = _refine(prof, grid[k0], rows)
    JJ = float((J * J).sum())
    ls_std = float(np.sqrt(float((r * r).sum()) / max(r.size - 1, 1) / JJ)) if JJ > 0 else np.inf
    # the sandwich over the held-out blocks (the residuals are correlated within a block)
    ub = np.unique(blk)
    sc = np.array([float((J[blk == b] * r[blk == b]).sum()) for b in ub])
    G = sc.size
    sand = float(np.sqrt((sc * sc).sum() * G / max(G - 1, 1)) / JJ) if JJ > 0 else np.inf
    std = max(ls_std, sand)
    coef = prof.fit(d, rows)
    n = robot.n_cables
    nuisance = {"offsets_n": coef[:n].tolist(), "mass_kg": float(coef[n]), "com_m": coef[n + 1:].tolist()}
    fold = blk % 2
    gains, folds_d, bg = [], [], []
    for f in (0, 1):
        tr, te = rows[fold == f], rows[fold != f]
        if tr.size < 50 or te.size < 50:
            return refuse(f"too few moving rows ({rows.size}) for two folds of {block:.3g} s blocks", d=d, std=std,
                          rows=int(rows.size))
        kf, _ = _grid_min(prof, tr, grid)
        df, _, _ = _refine(prof, grid[kf], tr)
        c1 = (prof.residual(df, te, prof.fit(df, tr)) ** 2).sum(axis=1)
        c0 = (prof.residual(prior, te, prof.fit(prior, tr)) ** 2).sum(axis=1)
        # the rows are correlated over the window: count the cost per window
        gains.append(0.5 * float((c0 - c1).sum()) / per_window)
        folds_d.append(df)
        bte = blk[fold != f]
        for j in np.unique(bte):
            m = bte == j
            bg.append(0.5 * float((c0[m] - c1[m]).sum()) / per_window)
    bg_a = np.asarray(bg)
    t_gain = (float(bg_a.mean() / (bg_a.std(ddof=1) / np.sqrt(bg_a.size)))
              if bg_a.size >= 3 and bg_a.std(ddof=1) > 0 else nan)
    spread = 0.5 * abs(folds_d[0] - folds_d[1])
    std = max(float(np.hypot(std, spread)), DELAY_STD_FLOOR_S, resolution)
    chi2 = ((d - prior) / std) ** 2
    need = float(chdtri(1, PRIOR_SIGNIFICANCE))
    total = float(sum(gains))
    fold_std = std * np.sqrt(2.0)
    step = float(np.median(np.diff(grid))) if grid.size > 1 else 0.0
    why = ""
    if k0 in (0, grid.size - 1) or not grid.min() + 0.5 * step <= d <= grid.max() - 0.5 * step:
        why = f"at the edge of the searched delays ({grid.min() * 1e3:g} to {grid.max() * 1e3:g} ms): {d * 1e3:.3g} ms"
    elif min(gains) <= 0 or total <= 1.0:
        why = (f"does not lower the held-out cost enough (folds {gains[0]:+.3g}, {gains[1]:+.3g}; needs > 0 each and "
               f"> 1 in total)")
    elif not t_gain >= MIN_GAIN_T:
        why = (f"the held-out gain is not significant (t = {t_gain:.3g} over {bg_a.size} held-out blocks, needs "
               f"{MIN_GAIN_T:g})")
    elif abs(folds_d[0] - folds_d[1]) > 3.0 * np.hypot(fold_std, fold_std):
        why = "confounded: the two folds' delays disagree beyond 3 std (model error the delay would absorb)"
    elif not chi2 >= need:
        why = (f"not distinguishable from the declared {prior * 1e3:.3g} ms: chi2 {chi2:.3g} (std {std * 1e3:.3g} ms, "
               f"fold disagreement included), needs {need:.3g} (p = {PRIOR_SIGNIFICANCE:g})")
    return TensionDelayCalibration(
        float(d), std, prior, pstd, not why,
        why or (f"{d * 1e3:.3g} +- {std * 1e3:.2g} ms lowers the held-out cost in both folds (t = {t_gain:.3g}); "
                f"chi2 {chi2:.3g} against the declared {prior * 1e3:.3g} ms"),
        heldout_gain=total, heldout_gain_folds=(gains[0], gains[1]), heldout_t=t_gain, prior_chi2=float(chi2),
        prior_chi2_needed=need, rows=int(rows.size), fold_values=(float(folds_d[0]), float(folds_d[1])),
        ls_std_s=ls_std, resolution_s=resolution, nuisance=nuisance)
