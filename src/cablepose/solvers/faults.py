"""Per-channel fault detection over a whole log (vectorized; used by DK, batch and the smoothers).

Detectors, each giving a mask (N, m) of bad readings in the robot's channel order:

- **range** (:func:`length_ranges`): a cable length outside what the geometry allows: below
  ``MIN_LENGTH_M`` (1 cm: the platform would be inside the pulley; a dead encoder reading 0) or
  above the longest cable the workspace box allows (farthest box corner + attachment radius +
  the half wrap pi r). Angles are not range-checked here (any value in (-pi, pi] is possible; unit
  mistakes are the log reader's job).
- **frozen** (:func:`frozen_mask`): a run of >= ``frozen_min_run`` identical consecutive readings
  of one channel while another channel of the same sensor moved by more than
  ``frozen_move_sigma`` of its standard deviation during the run, or changed its reading on at
  least half of the run's rows, and the channel itself changed on at least half of the 50 rows
  before the run (live readings carry noise; a stuck or dead encoder does not; a quantized sensor
  on a platform at rest, or a channel constant from the start, is not flagged).
- **slip** (:func:`slip_mask`): a lasting step in the least-squares residuals of the log's
  rows in the direction one cable length's offset would cause (a parity-space likelihood-ratio
  test; residuals do not follow the motion, so fast motion and stops are no steps). A cable
  slipping on its drum keeps its offset, so from the step on the channel is flagged to the end
  of the log or until a step back.

:func:`detect_channel_faults` runs them all and returns a :class:`FaultReport`; bad readings
are to be treated as missing (:meth:`FaultReport.apply`). After each solve, DK and batch DK
apply a per-sample gate (``FaultSettings.gate``) on the whitened residuals |r_i / sigma_i|: the
worst channel beyond it is dropped and the sample re-solved, while more than 6 residuals remain
and the Jacobian stays full rank (:func:`gate_order`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from cablepose.models.robot import Robot

__all__ = [
    "FaultSettings",
    "FaultReport",
    "detect_channel_faults",
    "length_ranges",
    "range_mask",
    "frozen_mask",
    "slip_mask",
    "flag_strings",
    "gate_order",
    "MIN_LENGTH_M",
]

#: Shortest plausible cable length (m): below it the attachment point is inside the pulley.
MIN_LENGTH_M = 0.01


@dataclass(frozen=True)
class FaultSettings:
    """Thresholds of the detectors (whitened units are multiples of the channel's std)."""

    frozen_min_run: int = 10  # rows of identical readings
    frozen_move_sigma: float = 10.0  # the other channels of the sensor moved more than this (in their std)
    slip_window_s: float = 0.5  # window on each side of a candidate step
    slip_sigma: float = 8.0  # standardized residual step of one length (see slip_mask)
    slip_share: float = 0.8  # that length explains at least this share of the step's energy
    slip_clip: float = 4.0  # whitened residuals are clipped to +-this before the window means
    slip_min_window: int = 8  # rows per window at least
    gate: float | None = 4.0  # per-sample gate on |r_i / sigma_i| after the solve (None: off)


@dataclass(frozen=True, eq=False)
class FaultReport:
    """Bad readings of a log. ``mask`` (N, m) is the union of the detector masks."""

    mask: np.ndarray
    range: np.ndarray
    frozen: np.ndarray
    slip: np.ndarray
    flags: np.ndarray  # (N,) object: ";"-separated tokens range:<ch>, frozen:<ch>, slip:<ch>
    channel_names: tuple[str, ...] = field(default=())

    def apply(self, Z: np.ndarray) -> np.ndarray:
        """A copy of ``Z`` with the bad readings set to NaN (missing)."""
        out = np.array(Z, dtype=float)
        out[self.mask] = np.nan
        return out

    def message(self, i: int) -> str:
        """Which channels of row ``i`` were dropped, for the estimate table's ``message``."""
        names = [self.channel_names[j] for j in np.flatnonzero(self.mask[i])]
        return f"dropped {', '.join(names)} (fault detection)" if names else ""


def length_ranges(robot: Robot) -> np.ndarray:
    """(n, 2) [min, max] physically possible length of each cable (m); see the module docstring."""
    from cablepose.solvers.plausibility import workspace_box

    box = workspace_box(robot)
    corners = np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    D = robot.entry_points_m
    far = np.linalg.norm(corners[None] - D[:, None], axis=-1).max(axis=1)
    hi = far + np.linalg.norm(robot.attachments_m, axis=1) + np.pi * robot.radii_m
    return np.stack([np.full(robot.n_cables, MIN_LENGTH_M), hi], axis=1)


def range_mask(robot: Robot, Z: np.ndarray) -> np.ndarray:
    """(N, m) lengths outside :func:`length_ranges` (NaN readings are not flagged)."""
    Z = np.asarray(Z, dtype=float)
    n = robot.n_cables
    out = np.zeros(Z.shape, dtype=bool)
    lim = length_ranges(robot)
    L = Z[:, :n]
    with np.errstate(invalid="ignore"):
        out[:, :n] = np.isfinite(L) & ((L < lim[:, 0]) | (L > lim[:, 1]))  # +-inf is its own status
    return out


def _runs(x: np.ndarray):
    """Start and stop (half-open) of runs of identical finite consecutive values in x (N,)."""
    N = x.size
    if N == 0:
        return np.zeros(0, int), np.zeros(0, int)
    same = np.zeros(N, dtype=bool)
    same[1:] = (x[1:] == x[:-1]) & np.isfinite(x[1:])
    start = np.flatnonzero(~same)
    stop = np.r_[start[1:], N]
    return start, stop


def frozen_mask(robot: Robot, Z: np.ndarray, settings: FaultSettings = FaultSettings()) -> np.ndarray:
    """(N, m) readings inside a frozen run while the sensor's other channels moved."""
    Z = np.asarray(Z, dtype=float)
    N, m = Z.shape
    out = np.zeros((N, m), dtype=bool)
    std = robot.channel_std
    for sl in robot.channel_slices().values():
        chans = np.arange(sl.start, sl.stop)
        if chans.size < 2:
            continue
        W = Wp = changed = None
        for a, c in enumerate(chans):
            start, stop = _runs(Z[:, c])
            long = (stop - start) >= settings.frozen_min_run
            s_, e_ = start[long], stop[long]
            if not s_.size:
                continue
            if W is None:
                W = Z[:, chans] / std[chans]
                Wp = np.vstack([W, np.full((1, chans.size), np.nan)])  # a row past the end for reduceat
                changed = np.vstack([np.zeros((1, chans.size)), np.cumsum(np.diff(W, axis=0) != 0, axis=0)])
            # all runs at once: the others' range (nanmax - nanmin) and share of changing rows
            edges = np.stack([s_, e_], axis=1).reshape(-1)
            oth = np.delete(np.arange(chans.size), a)
            with np.errstate(invalid="ignore"):
                moved = (np.fmax.reduceat(Wp[:, oth], edges, axis=0)[::2]
                         - np.fmin.reduceat(Wp[:, oth], edges, axis=0)[::2])
            changing = (changed[e_ - 1][:, oth] - changed[s_][:, oth]) / (e_ - s_ - 1)[:, None]
            hit = (np.fmax.reduce(np.where(np.isnan(moved), 0.0, moved), axis=1, initial=0.0)
                   > settings.frozen_move_sigma) | (changing.max(axis=1) >= 0.5)
            # ... and the channel itself was live before the run (a noise-free or constant
            # signal, e.g. a simulated yaw held at 0, is not a stuck encoder)
            s_, e_ = s_[hit], e_[hit]
            if not s_.size:
                continue
            b_ = np.maximum(0, s_ - 50)
            col = Z[:, c]
            fin = np.r_[0, np.cumsum(np.isfinite(col))]
            full = (fin[s_] - fin[b_]) == (s_ - b_)  # the 50 rows before are all finite: counts suffice
            live = np.r_[0, np.cumsum(np.diff(col) != 0)]
            n = s_ - b_ - 1
            with np.errstate(invalid="ignore", divide="ignore"):
                alive = (n >= 1) & ((live[np.maximum(s_ - 1, 0)] - live[b_]) / np.maximum(n, 1) >= 0.5)
            for k in np.flatnonzero(~full):
                before = col[b_[k] : s_[k]]
                before = before[np.isfinite(before)]
                alive[k] = before.size >= 2 and (np.diff(before) != 0).mean() >= 0.5
            for s, e in zip(s_[alive], e_[alive]):
                out[s:e, c] = True
    return out


def _frozen_mask_reference(robot: Robot, Z: np.ndarray, settings: FaultSettings = FaultSettings()) -> np.ndarray:
    """:func:`frozen_mask` run by run (the reference its vectorized form is tested against)."""
    Z = np.asarray(Z, dtype=float)
    N, m = Z.shape
    out = np.zeros((N, m), dtype=bool)
    std = robot.channel_std
    for sl in robot.channel_slices().values():
        chans = np.arange(sl.start, sl.stop)
        if chans.size < 2:
            continue
        W = Z[:, chans] / std[chans]
        for a, c in enumerate(chans):
            start, stop = _runs(Z[:, c])
            long = (stop - start) >= settings.frozen_min_run
            for s, e in zip(start[long], stop[long]):
                others = np.delete(W[s:e], a, axis=1)
                with np.errstate(invalid="ignore"):
                    moved = np.nanmax(others, axis=0) - np.nanmin(others, axis=0)
                    changing = (np.diff(others, axis=0) != 0).mean(axis=0)  # noise keeps live readings changing
                # ... and the channel itself was live before the run (a noise-free or constant
                # signal, e.g. a simulated yaw held at 0, is not a stuck encoder)
                before = Z[max(0, s - 50) : s, c]
                before = before[np.isfinite(before)]
                alive = before.size >= 2 and (np.diff(before) != 0).mean() >= 0.5
                if alive and (np.nanmax(moved, initial=0.0) > settings.frozen_move_sigma or np.nanmax(changing) >= 0.5):
                    out[s:e, c] = True
    return out


def _window_rows(t: np.ndarray, seconds: float, minimum: int) -> int:
    dt = np.diff(t)
    dt = dt[np.isfinite(dt) & (dt > 0)]
    step = float(np.median(dt)) if dt.size else 1.0
    return max(minimum, int(round(seconds / step)))


def _residual_projection(robot: Robot, Z: np.ndarray, xyz_rpy: np.ndarray, kernel: str | None = None):
    """Least-squares whitened residuals rw (N, m) near the solutions and the diagonal of the residual-maker
    Q = I - Jw (Jw^T Jw)^-1 Jw^T (N, m); NaN where a reading is unused or the row unsolved.

    ``kernel``: ``"numba"`` (:func:`cablepose.solvers.leverage.projection_rows`, one compiled pass
    per row; rows it cannot decide go to the numpy code), ``"numpy"`` (the reference) or None:
    numba when importable."""
    Z = np.asarray(Z, dtype=float)
    X = np.asarray(xyz_rpy, dtype=float)
    N, m = Z.shape
    rw_out = np.full((N, m), np.nan)
    q_out = np.full((N, m), np.nan)
    ok = np.isfinite(X).all(axis=1)
    if not ok.any():
        return rw_out, q_out
    idx = np.flatnonzero(ok)
    if kernel != "numpy":
        from cablepose.solvers import leverage

        if leverage.resolve(kernel) == "numba":
            rw, q, code = leverage.projection_rows(robot, Z[idx], X[idx])
            rw_out[idx], q_out[idx] = rw, q
            rest = idx[code == 2]
            if rest.size:
                rw_out[rest], q_out[rest] = _projection_numpy(robot, Z[rest], X[rest])
            return rw_out, q_out
    rw_out[idx], q_out[idx] = _projection_numpy(robot, Z[idx], X[idx])
    return rw_out, q_out


def _projection_numpy(robot: Robot, Z: np.ndarray, X: np.ndarray):
    """The reference of :func:`_residual_projection` on rows with finite poses."""
    from cablepose.models.measurements import predict, residuals
    from cablepose.models.rotations import rotation_from_rpy

    std = robot.channel_std
    pred = predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3])
    r = residuals(robot, pred.h, Z)
    used = np.isfinite(r) & pred.valid
    rw = np.where(used, r, 0.0) / std
    Jw = np.where(used[..., None], pred.J, 0.0) / std[:, None]
    H = Jw.transpose(0, 2, 1) @ Jw
    good = np.linalg.cond(H) < 1e12
    Hi = np.zeros_like(H)
    Hi[good] = np.linalg.inv(H[good])
    lev = np.einsum("nki,nij,nkj->nk", Jw, Hi, Jw)
    q = 1.0 - lev
    # the least-squares residuals (one Gauss-Newton step on): a solution stopped early (set B)
    # still carries part of its start in r, which would follow the motion
    rw = rw - np.einsum("nki,ni->nk", Jw, np.einsum("nij,nj->ni", Hi, np.einsum("nki,nk->ni", Jw, rw)))
    bad = ~used | ~good[:, None]
    rw[bad] = np.nan
    q[bad] = np.nan
    return rw, q


def _slip_scan(rw, q, fin, w: int, steady: np.ndarray, settings: FaultSettings, kernel: str | None = None):
    """The window statistics of :func:`slip_mask` at every candidate row i = w .. N - w: per
    row the channel with the largest |T_c| (``best``), that |T| (``a_best``), its signed T
    (``t_best``) and the step's energy sum_c D_c^2 / mean_c(1/n_l + 1/n_r) (``energy``).
    ``rw`` (spike rows NaN), ``q``, ``fin`` = isfinite(rw): (N, m); ``steady`` (K,): the set of
    channels in use is the same across the two windows. ``kernel``: ``"numba"``
    (:func:`cablepose.solvers.leverage.slip_scan_rows`, one pass without (N, m) temporaries; the
    same operations, so the same numbers except the energy's sum order), ``"numpy"`` (the
    reference) or None: numba when importable."""
    if kernel != "numpy":
        from cablepose.solvers.kernels import resolve

        if resolve(kernel) == "numba":
            from cablepose.solvers.leverage import slip_scan_rows

            return slip_scan_rows(rw, q, fin, w, steady, settings.slip_clip)
    N, m = rw.shape
    # winsorized: what is left of a spike moves a window mean by at most slip_clip / w
    V = np.clip(np.where(fin, rw, 0.0), -settings.slip_clip, settings.slip_clip)
    cs, cq, cn = np.zeros((N + 1, m)), np.zeros((N + 1, m)), np.zeros((N + 1, m))  # running sums from 0
    np.cumsum(V, axis=0, out=cs[1:])
    np.cumsum(np.where(fin, q, 0.0), axis=0, out=cq[1:])
    np.cumsum(fin, axis=0, out=cn[1:])
    # cs[i - w], cs[i], cs[i + w] (and the same of cq, cn) as slices: views, no (N, m) copies
    lo_, mid_, hi_ = slice(0, N - 2 * w + 1), slice(w, N - w + 1), slice(2 * w, N + 1)
    nl, nr = cn[mid_] - cn[lo_], cn[hi_] - cn[mid_]
    enough = (nl >= max(2, w // 2)) & (nr >= max(2, w // 2))
    ok = enough & np.asarray(steady, dtype=bool)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        D = np.where(ok, (cs[hi_] - cs[mid_]) / nr - (cs[mid_] - cs[lo_]) / nl, 0.0)
        Q = (cq[hi_] - cq[lo_]) / (nl + nr)
        T = np.where(ok & (Q > 1e-6), D / np.sqrt(Q * (1.0 / nl + 1.0 / nr)), 0.0)
    D = np.where(np.isfinite(D), D, 0.0)
    T = np.where(np.isfinite(T), T, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # rows with no usable window: nan, handled below
        scale = np.nanmean(np.where(ok, 1.0 / nl + 1.0 / nr, np.nan), axis=1)
        energy = np.where(np.isfinite(scale), (D * D).sum(axis=1) / scale, 0.0)
    A = np.abs(T)
    best = np.argmax(A, axis=1)  # the likelihood-ratio test's choice among all channels ...
    rows = np.arange(A.shape[0])
    return best, A[rows, best], T[rows, best], energy


def slip_mask(robot: Robot, t, Z: np.ndarray, xyz_rpy: np.ndarray,
              settings: FaultSettings = FaultSettings(), projection=None, kernel: str | None = None) -> np.ndarray:
    """(N, m) cable lengths after a slip, from the least-squares solutions ``xyz_rpy`` (N, 6).

    Residuals do not follow the motion, only the readings' errors: a lasting offset d on channel
    c steps the whitened residual vector by about d / sigma_c (I - P) e_c (P the hat matrix).
    With Delta the difference of the mean residual vectors over the ``slip_window_s`` after and
    before a row (w rows each), T_c = Delta_c / sqrt(Q_cc 2 / w) is channel c's standardized
    step (the generalized likelihood-ratio test of an offset on c). A step counts if c is a
    length and has the largest |T_c| of all channels (a swivel's stiction release is no slip), |T_c| > ``slip_sigma`` and c explains most of it (T_c^2 >=
    ``slip_share`` of the step's energy, so a change that all channels share is no slip), and the set of channels in use is the same on both sides.
    From the step on, the channel is flagged to the end of the log or to a step back.

    ``projection``: (rw, q) of :func:`_residual_projection` at these poses when the caller has them
    (batch DK's compiled kernel leaves them at its solutions); they are not modified.
    ``kernel``: the window statistics (:func:`_slip_scan`).
    """
    Z = np.asarray(Z, dtype=float)
    N, m = Z.shape
    out = np.zeros((N, m), dtype=bool)
    w = _window_rows(np.asarray(t, dtype=float), settings.slip_window_s, settings.slip_min_window)
    if N < 2 * w:
        return out
    if projection is None:
        rw, q = _residual_projection(robot, Z, xyz_rpy)
    else:
        rw, q = np.array(projection[0], dtype=float, copy=True), np.asarray(projection[1], dtype=float)
    # isolated outlier rows (spikes: a standardized residual beyond slip_clip on a row whose
    # neighbours are mostly clean) are left out of the window means; a slip's rows are not isolated
    with np.errstate(invalid="ignore", divide="ignore"):
        worst = np.nanmax(np.abs(rw) / np.sqrt(q), axis=1, initial=0.0)
    out_row = worst > settings.slip_clip
    share = np.convolve(out_row.astype(float), np.ones(2 * w + 1), mode="same") / (2 * w + 1)
    spike = out_row & (share < 0.5)
    rw[spike] = np.nan
    fin = np.isfinite(rw)
    i = np.arange(w, N - w + 1)
    # the set of channels in use must not change across the two windows (spike rows aside)
    pattern = (fin @ (1 << (np.arange(m, dtype=np.int64) % 62))).astype(np.int64)
    keep_rows = np.flatnonzero(~spike)
    if keep_rows.size:
        pattern = pattern[keep_rows[np.clip(np.searchsorted(keep_rows, np.arange(N), side="right") - 1, 0, None)]]
    change = np.r_[0, np.cumsum(pattern[1:] != pattern[:-1])]
    steady = change[i + w - 1] == change[i - w]
    best, a_best, t_best, energy = _slip_scan(rw, q, fin, w, steady, settings, kernel)
    big = (best < robot.n_cables) & (a_best > settings.slip_sigma) & (a_best ** 2 >= settings.slip_share * energy)
    cand = np.flatnonzero(big)
    steps = []
    while cand.size:  # strongest first; a step's own echoes lie within w rows of it
        k = int(cand[np.argmax(a_best[cand])])
        steps.append((int(i[k]), int(best[k]), float(t_best[k])))
        cand = cand[np.abs(cand - k) > w]
    steps.sort()
    for c in range(robot.n_cables):
        mine = [(row, size) for row, cc, size in steps if cc == c]
        level = 0.0
        for q_, (row, size) in enumerate(mine):
            level = level + size if level == 0.0 or np.sign(size) == np.sign(level) else 0.0
            stop = mine[q_ + 1][0] if q_ + 1 < len(mine) else N
            if level != 0.0:
                out[row:stop, c] = True
    return out


def gate_order(residuals: np.ndarray, std: np.ndarray, gate: float | None) -> np.ndarray:
    """(N,) channel to drop from each sample (-1: none): the largest |r_i / sigma_i| where it
    exceeds ``gate`` and the sample has more than 6 residuals. NaN residuals are unused."""
    r = np.atleast_2d(np.asarray(residuals, dtype=float))
    out = np.full(r.shape[0], -1, dtype=np.int64)
    if gate is None:
        return out
    e = np.abs(r / std)
    used = np.isfinite(e)
    e = np.where(used, e, -1.0)
    worst = np.argmax(e, axis=1)
    hit = (e[np.arange(r.shape[0]), worst] > gate) & (used.sum(axis=1) > 6)
    out[hit] = worst[hit]
    return out


def flag_strings(names, masks: dict[str, np.ndarray]) -> np.ndarray:
    """(N,) ";"-separated tokens ``<kind>:<channel>`` from per-kind (N, m) masks."""
    first = next(iter(masks.values()))
    N = first.shape[0]
    flags = np.full(N, "", dtype=object)
    both = np.concatenate([np.asarray(mk, dtype=bool) for mk in masks.values()], axis=1)  # (N, kinds * m)
    rows = np.flatnonzero(both.any(axis=1))
    if not rows.size:
        return flags
    tokens = [f"{kind}:{names[j]}" for kind, mk in masks.items() for j in range(mk.shape[1])]
    # one string per distinct pattern of bad readings (a slip flags every row after it alike)
    patterns, inverse = np.unique(both[rows], axis=0, return_inverse=True)
    text = np.array([";".join(tokens[k] for k in np.flatnonzero(pt)) for pt in patterns], dtype=object)
    flags[rows] = text[inverse.reshape(-1)]
    return flags


def detect_channel_faults(robot: Robot, t, Z, *, settings: FaultSettings = FaultSettings(),
                          xyz_rpy: np.ndarray | None = None, sensors: str | None = None,
                          masks: tuple[np.ndarray, np.ndarray] | None = None, projection=None) -> FaultReport:
    """Run the range, frozen and slip detectors over a log (see the module docstring).

    ``t`` (N,) s; ``Z`` (N, m) in channel order, NaN = missing. The slip detector needs
    least-squares solutions of the rows: pass them (``xyz_rpy``, e.g. from batch DK with the
    range and frozen readings removed) or a batch DK of the log is run here (a few microseconds
    per row). ``masks``: (:func:`range_mask`, :func:`frozen_mask`) of this ``Z`` when the caller
    has them already (batch DK removes those readings before its first solve). ``projection``:
    see :func:`slip_mask` (only with ``xyz_rpy``). Inputs are not modified.
    """
    from cablepose.solvers.dk import measurement_matrix_mask

    Z = measurement_matrix_mask(robot, Z, sensors)
    t = np.asarray(t, dtype=float)
    if t.shape != (Z.shape[0],):
        raise ValueError(f"t: expected {Z.shape[0]} sample times, got shape {t.shape}")
    rng, frz = (range_mask(robot, Z), frozen_mask(robot, Z, settings)) if masks is None else masks
    frz = frz & ~rng
    Zc = np.where(rng | frz, np.nan, Z)
    Zc[np.isinf(Zc)] = np.nan
    if xyz_rpy is None:
        projection = None  # belongs to given poses only
        from cablepose.solvers.batch import solve_batch
        from cablepose.solvers.termination import set_b

        xyz_rpy = solve_batch(robot, Zc, set_b(robot, 3.0), covariance=False, faults=None, loss="none").xyz_rpy
    slp = slip_mask(robot, t, Zc, xyz_rpy, settings, projection=projection) & np.isfinite(Zc)
    masks = {"range": rng, "frozen": frz, "slip": slp}
    mask = rng | frz | slp
    return FaultReport(mask, rng, frz, slp, flag_strings(robot.channel_names, masks), tuple(robot.channel_names))
