"""Per-channel fault detection over a whole log (vectorized; used by DK, batch and the smoothers).

Detectors, each giving a mask (N, m) of bad readings in the robot's channel order:

- **range** (:func:`length_ranges`): a cable length outside what the geometry allows: below
  ``MIN_LENGTH_M`` (1 cm: the platform would be inside the pulley; a dead encoder reading 0) or
  above the longest cable the workspace box allows (farthest box corner + attachment radius +
  the half wrap pi r). Angles are not range-checked here (any value in (-pi, pi] is possible; unit
  mistakes are the log reader's job).
- **frozen** (:func:`frozen_mask`): a run of identical readings of one channel (at least
  ``frozen_min_readings`` finite ones, whatever the rate) while the motion that the other
  sensors show, through the estimated poses of the rows, should have moved it by more than
  ``frozen_move_sigma`` times the larger of its quantization step and its std (plus
  ``frozen_noise_sigma`` times the noise of that prediction). A locked winch (constant lengths
  the poses agree with), an encoder holding one count at a turning point, pulley stiction below
  the breakaway angle, or a channel constant from the start on a platform at rest are healthy.
- **slip** (:func:`slip_mask`): a lasting step in the least-squares residuals of the log's
  rows in the direction one cable length's offset would cause (a parity-space likelihood-ratio
  test; residuals do not follow the motion, so fast motion and stops are no steps). A cable
  slipping on its drum keeps its offset, so from the step on the channel is flagged to the end
  of the log or until a step back.

:func:`detect_channel_faults` runs them all on given poses (the detectors never solve: their
caller gives least-squares solutions of the rows, e.g. batch DK with the range faults removed)
and returns a :class:`FaultReport`; bad readings
are to be treated as missing (:meth:`FaultReport.apply`). After each solve, DK and batch DK
apply a per-sample gate (``FaultSettings.gate``) on the whitened residuals |r_i / (s_i sigma_i)|:
when one is beyond it, the sample is re-solved without each of the channels whose removal
lowers its whitened cost most by the exact leave-one-out drop of linear least squares
(e_i^2 / (1 - h_ii) from the hat matrix; :func:`gate_candidates`), and the removal that leaves
the lowest cost is kept (:func:`gate_decide`), not the largest residual's: at low redundancy
a wrong reading with a high leverage pulls the pose and shows in the other channels'
residuals. This repeats while more than 6 residuals remain (:func:`gate_order`). When no single channel
explains the excess (7 residuals: every removal fits alike; no removal with a solution; or the
two best removals within ``gate_margin`` of each other) the sample is not solved: status ``poorly_determined``, flags
``inconsistent`` and ``suspect:<ch>`` (the removal that fits best, for the findings)
(:data:`INCONSISTENT`). s_i (:func:`gate_scale`, ``FaultReport.gate_std``) is
the channel's own scatter on the log over its std, in [1, 1.5].
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from cablepose.models.measurements import sensor_mask
from cablepose.models.robot import Robot
from cablepose.solvers.termination import ACCURACY_POSITION_M, ACCURACY_ROTATION_RAD, STD_BOUND_K

__all__ = [
    "FaultSettings",
    "FaultReport",
    "detect_channel_faults",
    "length_ranges",
    "range_mask",
    "frozen_mask",
    "quantization_step",
    "slip_mask",
    "flag_strings",
    "gate_order",
    "gate_candidates",
    "gate_decide",
    "whitened_cost",
    "GATE_CANDIDATES",
    "GATE_CONSISTENCY_PROBABILITY",
    "gate_scale",
    "own_normalized_residuals",
    "own_residuals",
    "INCONSISTENT",
    "MIN_LENGTH_M",
]

#: Shortest plausible cable length (m): below it the attachment point is inside the pulley.
MIN_LENGTH_M = 0.01


@dataclass(frozen=True)
class FaultSettings:
    """Thresholds of the detectors (whitened units are multiples of the channel's std)."""

    frozen_min_readings: int = 3  # finite identical readings in a run at least (a count, not a duration)
    frozen_move_sigma: float = 5.0  # the others' prediction moved more than this x max(step, std) ...
    frozen_noise_sigma: float = 3.0  # ... plus this x that prediction's own std
    slip_window_s: float = 0.5  # window on each side of a candidate step
    slip_sigma: float = 8.0  # standardized residual step of one length (see slip_mask)
    slip_share: float = 0.8  # that length explains at least this share of the step's energy
    slip_clip: float = 4.0  # whitened residuals are clipped to +-this before the window means
    slip_min_window: int = 8  # rows per window at least
    gate: float | None = 4.0  # per-sample gate on |r_i / (s_i sigma_i)| after the solve (None: off) ...
    gate_scale_max: float = 1.5  # ... s_i: the channel's scatter on this log over its std, in [1, this]
    #: the best single-channel removal must lower the whitened cost by this much more than the
    #: second best (a likelihood ratio of exp(margin / 2) = 90 between the two explanations)
    gate_margin: float = 9.0


@dataclass(frozen=True, eq=False)
class FaultReport:
    """Bad readings of a log. ``mask`` (N, m) is the union of the detector masks."""

    mask: np.ndarray
    range: np.ndarray
    frozen: np.ndarray
    slip: np.ndarray
    flags: np.ndarray  # (N,) object: ";"-separated tokens range:<ch>, frozen:<ch>, slip:<ch>
    channel_names: tuple[str, ...] = field(default=())
    #: (m,) the gate's scale per channel (:func:`gate_scale`): the gate applies to |r / (s sigma)|
    gate_scale: np.ndarray | None = None

    def gate_std(self, robot: Robot) -> np.ndarray:
        """(m,) the stds the per-sample gate divides the residuals by: sigma times the scale."""
        s = np.ones(robot.n_channels) if self.gate_scale is None else self.gate_scale
        return robot.channel_std * s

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
    """Start and stop (half-open) of runs of identical consecutive values in x (N,), NaN rows
    skipped: indices into x. A run holds its value on every finite row in [start, stop)."""
    x = np.asarray(x, dtype=float)
    idx = np.flatnonzero(np.isfinite(x))
    if not idx.size:
        return np.zeros(0, int), np.zeros(0, int)
    v = x[idx]
    same = np.r_[False, v[1:] == v[:-1]]
    first = np.flatnonzero(~same)
    last = np.r_[first[1:], v.size] - 1
    return idx[first], idx[last] + 1


def quantization_step(x: np.ndarray) -> float:
    """The smallest nonzero change between consecutive finite readings of a channel (its
    quantization step when the readings are quantized; 0 when they never change)."""
    x = np.asarray(x, dtype=float)
    v = x[np.isfinite(x)]
    d = np.abs(np.diff(v))
    d = d[d > 0]
    return float(d.min()) if d.size else 0.0


def _loo_deviation(robot: Robot, projection) -> tuple[np.ndarray, np.ndarray]:
    """Per reading, the held reading minus what the other channels of its row predict
    (z_c - h_c without c = sigma_c rw_c / Q_cc, the deleted residual of linear least squares)
    and that prediction's std sigma_c sqrt(1 / Q_cc - 1); NaN where unused."""
    rw, q = projection
    std = robot.channel_std
    with np.errstate(invalid="ignore", divide="ignore"):
        good = np.isfinite(rw) & (q > 1e-3)
        dev = np.where(good, std * rw / np.where(good, q, 1.0), np.nan)
        noise = np.where(good, std * np.sqrt(np.maximum(1.0 / np.where(good, q, 1.0) - 1.0, 0.0)), np.nan)
    return dev, noise


def _frozen_runs(robot: Robot, Z: np.ndarray, projection, settings: FaultSettings):
    """Frozen runs (channel, start, stop, score) of :func:`frozen_mask`; score > 1 = frozen
    (the predicted motion over its threshold)."""
    N, m = Z.shape
    dev, noise = _loo_deviation(robot, projection)
    std = robot.channel_std
    found = []
    for c in range(m):
        col = Z[:, c]
        start, stop = _runs(col)
        fin = np.r_[0, np.cumsum(np.isfinite(col))]
        long = (fin[stop] - fin[start]) >= settings.frozen_min_readings
        if not long.any():
            continue
        unit = settings.frozen_move_sigma * max(quantization_step(col), float(std[c]))
        for s, e in zip(start[long], stop[long]):
            d = dev[s:e, c]
            ok = np.isfinite(d)
            if ok.sum() < settings.frozen_min_readings:
                continue
            d = d[ok]
            lo, hi = np.quantile(d, [0.1, 0.9])
            if hi - lo <= unit:
                continue
            # the prediction's noise: white from row to row, so its scatter shows in the
            # differences of consecutive rows (the motion is smooth); the model's where few rows
            scatter = (1.4826 / np.sqrt(2.0)) * float(np.median(np.abs(np.diff(d)))) if d.size >= 30 else \
                float(np.median(noise[s:e, c][ok]))
            score = (hi - lo) / (unit + settings.frozen_noise_sigma * scatter)
            if score > 1.0:
                found.append((c, int(s), int(e), float(score)))
    return found


def frozen_mask(robot: Robot, t, Z: np.ndarray, xyz_rpy: np.ndarray, settings: FaultSettings = FaultSettings(),
                projection=None) -> np.ndarray:
    """(N, m) readings held constant while the motion the other sensors show should have moved
    them by more than ``frozen_move_sigma`` of max(quantization step, std) (module docstring).

    The motion comes from the poses ``xyz_rpy`` (N, 6) of the rows (least-squares solutions;
    NaN = unsolved): on each run of identical finite readings of a channel, the other channels'
    prediction of it, z_c - sigma_c rw_c / Q_cc (:func:`_loo_deviation`), spans a range
    (10th to 90th percentile over the run); the run is frozen when that range exceeds
    ``frozen_move_sigma`` max(step_c, sigma_c) plus ``frozen_noise_sigma`` times the
    prediction's own scatter (from the differences of consecutive rows, white noise against a
    smooth motion; from the model's stds on runs of fewer than 30 readings). Runs, not rows, are
    counted, so the rule does not depend on the log's rate; a locked winch (the poses keep the
    length) and an encoder holding one count at a turning point (the motion is below a step)
    are not frozen. A frozen channel pulls the poses of its rows: the channel with the largest
    score is taken first, its runs removed and the residuals of those rows recomputed without
    them before the others are tested again. ``t`` is unused (the detectors' signature).
    ``projection``: (rw, q) of :func:`_residual_projection` of ``Z`` at these poses.
    """
    Z = np.array(Z, dtype=float)
    N, m = Z.shape
    out = np.zeros((N, m), dtype=bool)
    if N < settings.frozen_min_readings:
        return out
    X = np.asarray(xyz_rpy, dtype=float)
    if projection is None:
        projection = _residual_projection(robot, Z, X)
    rw, q = np.array(projection[0], dtype=float), np.array(projection[1], dtype=float)
    for _ in range(m):
        found = _frozen_runs(robot, Z, (rw, q), settings)
        if not found:
            break
        best = max(found, key=lambda f: f[3])[0]
        rows = []
        for c, s, e, _score in found:
            if c == best:
                out[s:e, c] = np.isfinite(Z[s:e, c])
                Z[s:e, c] = np.nan
                rows.append(np.arange(s, e))
        rows = np.unique(np.concatenate(rows))
        rw[rows], q[rows] = _residual_projection(robot, Z[rows], X[rows])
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
                rw_out[rest], q_out[rest] = projection_numpy(robot, Z[rest], X[rest])
            return rw_out, q_out
    rw_out[idx], q_out[idx] = projection_numpy(robot, Z[idx], X[idx])
    return rw_out, q_out


def projection_numpy(robot: Robot, Z: np.ndarray, X: np.ndarray):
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
    Any N: a log shorter than two windows (2w rows) has no slip.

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
    cum = np.r_[0, np.cumsum(out_row)]  # share of outlier rows in the 2w + 1 rows centred on each row
    rows_ = np.arange(N)
    share = (cum[np.minimum(rows_ + w + 1, N)] - cum[np.maximum(rows_ - w, 0)]) / (2 * w + 1)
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


def gate_scale(projection, settings: FaultSettings = FaultSettings()) -> np.ndarray:
    """(m,) per channel, its scatter on this log over its std, in [1, ``gate_scale_max``]: the
    95th percentile of the standardized least-squares residuals rw / sqrt(Q) (unit normal under
    the model) about their median, over 1.96 (the normal's). Healthy channels whose errors have heavier tails
    than their std (swivel stiction at low tension: up to 4.5 std) are not cut by the gate on
    every such row; the percentile ignores up to 5% of faulty rows (1% of 25-std spikes leave
    it alone), a constant offset is no scatter, and the cap keeps a wrong channel far beyond the
    gate."""
    rw, q = projection
    m = rw.shape[1]
    out = np.ones(m)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = rw / np.sqrt(q)
    for c in range(m):
        v = u[:, c][np.isfinite(u[:, c])]
        if v.size >= 100:  # a tail quantile needs rows; the scatter about the median (an offset is no scatter)
            v = np.abs(v - np.median(v))
            out[c] = float(np.clip(np.quantile(v, 0.95) / 1.960, 1.0, settings.gate_scale_max))
    return out


def own_normalized_residuals(robot: Robot, Z: np.ndarray, xyz_rpy: np.ndarray) -> np.ndarray:
    """(N, m) |w_c| of each reading against its own row's other readings alone: the row's
    least-squares residual at (one Gauss-Newton step from) ``xyz_rpy``, whitened by the robot's
    stds, over sqrt(1 - h_cc) (the leave-one-out deleted residual over its std: unit normal when
    the row's readings agree). NaN where the row cannot judge the reading: unused, h_cc >= 0.999
    (the fit passes through it) or 6 readings or fewer."""
    return own_residuals(robot, Z, xyz_rpy)[0]


def own_residuals(robot: Robot, Z: np.ndarray, xyz_rpy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(w, q), each (N, m): ``w`` as :func:`own_normalized_residuals`, and ``q`` = 1 - h_cc, the
    share of a fault of reading c that its row's least-squares residual keeps (NaN where unused).
    A fault of f std on reading c moves w_c by f sqrt(q) on average: a row with little
    redundancy (q small: the fit follows the reading) sees even a large fault as a small w."""
    rw, q = _residual_projection(robot, np.asarray(Z, dtype=float), np.asarray(xyz_rpy, dtype=float))
    k = np.isfinite(np.asarray(Z, dtype=float)).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(np.isfinite(rw) & (q > 1e-3) & (k > 6)[:, None], np.abs(rw) / np.sqrt(q), np.nan)
    return w, np.where(np.isfinite(rw), q, np.nan)


#: :func:`gate_decide` code of a sample beyond the gate that no single channel's removal
#: explains (not solved: ``poorly_determined``, flags ``inconsistent`` and ``suspect:<ch>``)
INCONSISTENT = -2
#: Channels the gate re-solves a sample without: the largest linear leave-one-out cost drops.
GATE_CANDIDATES = 3


def gate_candidates(robot: Robot, Z: np.ndarray, xyz_rpy: np.ndarray, top: int = GATE_CANDIDATES) -> np.ndarray:
    """(N, top) the channels whose removal would lower each sample's whitened cost most, best
    first (-1: no more candidates), by the exact leave-one-out drop of linear least squares at
    the solution, e_c^2 / (1 - h_cc) (e: the residuals the solve leaves, h: the leverages of the
    hat matrix Jw (Jw^T Jw)^-1 Jw^T, whitened by the robot's stds as the solve is). A channel
    with h_cc >= 0.999 is no candidate (the fit passes through it). ``Z`` (N, m): the readings
    each sample was solved on (NaN = unused); ``xyz_rpy`` (N, 6) its solutions. The drop is
    linear: the gate re-solves without each candidate and compares (:func:`gate_decide`)."""
    Z = np.atleast_2d(np.asarray(Z, dtype=float))
    X = np.atleast_2d(np.asarray(xyz_rpy, dtype=float))
    N, m = Z.shape
    out = np.full((N, top), -1, dtype=np.int64)
    if not N:
        return out
    rw, q = _residual_projection(robot, Z, X)
    with np.errstate(invalid="ignore", divide="ignore"):
        drop = np.where(np.isfinite(rw) & (q > 1e-3), rw * rw / q, -np.inf)
    order = np.argsort(-drop, axis=1)[:, :top]
    k = order.shape[1]
    fin = np.isfinite(np.take_along_axis(drop, order, axis=1))
    out[:, :k] = np.where(fin, order, -1)
    return out


#: Two removals whose poses differ by less than this (m, rad: the 1-std accuracy an ok row must
#: have, termination.ACCURACY_* / STD_BOUND_K) give the same answer: either may be kept.
GATE_SAME_POSE = (ACCURACY_POSITION_M / STD_BOUND_K, ACCURACY_ROTATION_RAD / STD_BOUND_K)


def _pose_gap(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position m, rotation rad) distance of poses [x, y, z, roll, pitch, yaw] (..., 6)."""
    from cablepose.models.rotations import rotation_from_rpy

    dp = np.linalg.norm(a[..., :3] - b[..., :3], axis=-1)
    Ra, Rb = rotation_from_rpy(a[..., 3:].reshape(-1, 3)), rotation_from_rpy(b[..., 3:].reshape(-1, 3))
    c = (np.trace(Ra.transpose(0, 2, 1) @ Rb, axis1=1, axis2=2) - 1.0) / 2.0
    return dp, np.arccos(np.clip(c, -1.0, 1.0)).reshape(dp.shape)


#: A sample whose drop is not distinguishable is kept whole (solved on all its readings, nothing
#: dropped) while its whitened cost is within the chi-square quantile of this probability for
#: its redundancy (a reading just beyond the gate is noise as likely as a fault); beyond it, it
#: is refused (INCONSISTENT).
GATE_CONSISTENCY_PROBABILITY = 1e-6


def gate_decide(candidates: np.ndarray, costs: np.ndarray, n_readings: np.ndarray,
                margin: float = FaultSettings.gate_margin,
                poses: np.ndarray | None = None,
                full_cost: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(choice, pick, best), each (N,), of samples beyond the gate, from the whitened costs
    (N, K) of their re-solves without each of ``candidates`` (N, K) (:func:`gate_candidates`;
    inf: no candidate, or no solution without it), ``n_readings`` (N,) the readings used.

    ``best``: the candidate whose removal leaves the lowest cost (the linear best where none
    solves; -1 without candidates or with fewer than 8 readings); ``pick``: its column. ``choice``: ``best``, or
    :data:`INCONSISTENT` where no single removal is distinguishable: fewer than 8 readings (7:
    every removal fits alike), no removal with a solution, or the second best within ``margin``
    of the best (two explanations alike likely: a likelihood ratio below exp(margin / 2)) while
    their poses (``poses`` (N, K, 6), the re-solves') differ by more than
    :data:`GATE_SAME_POSE` (a healthy reading just beyond the gate: either removal gives the
    same pose, and the best is kept). Where no removal is chosen and the sample's own whitened
    cost with every reading (``full_cost`` (N,)) is within the chi-square quantile of
    :data:`GATE_CONSISTENCY_PROBABILITY` for n_readings - 6 degrees of freedom, ``choice`` is -1:
    nothing is dropped and the sample stays solved (its excess is not beyond its noise)."""
    C = np.atleast_2d(np.asarray(candidates))
    cost = np.atleast_2d(np.asarray(costs, dtype=float))
    N = C.shape[0]
    rows = np.arange(N)
    srt = np.sort(cost, axis=1)
    pick = np.argmin(cost, axis=1)
    c1 = srt[:, 0]
    c2 = srt[:, 1] if cost.shape[1] > 1 else np.full(N, np.inf)
    solved = np.isfinite(c1)
    pick = np.where(solved, pick, 0)
    enough = np.asarray(n_readings) >= 8
    best = np.where(enough, C[rows, pick], -1)  # with 7 readings every removal fits exactly: no suspect
    with np.errstate(invalid="ignore"):
        close = cost - c1[:, None] < margin  # the best itself and its rivals within the margin
        ok = solved & enough & ~((c2 - c1) < margin)
    if poses is not None:
        P = np.asarray(poses, dtype=float)
        amb = np.flatnonzero(solved & enough & ~ok)
        if amb.size:
            dp, dr = _pose_gap(P[amb], np.repeat(P[amb, pick[amb]][:, None, :], P.shape[1], axis=1))
            same = (dp <= GATE_SAME_POSE[0]) & (dr <= GATE_SAME_POSE[1])
            ok[amb] = np.all(same | ~close[amb], axis=1)
    choice = np.where(ok, best, INCONSISTENT)
    if full_cost is not None and (~ok).any():  # (the quantile only when a row needs it)
        dof = np.maximum(np.asarray(n_readings) - 6, 1)
        calm = ~ok & (np.asarray(full_cost, dtype=float) <= chi2_isf(dof, GATE_CONSISTENCY_PROBABILITY))
        choice = np.where(calm, -1, choice)
    return choice, np.where(ok, pick, -1), best


#: scipy.special.chdtri(dof, p) (the chi-square quantile of the upper-tail probability p, chi2.isf)
#: for dof 1..40 at the gates' probabilities, scipy's values to the bit (tests/test_chi2_table.py):
#: the dk path's gates then never import scipy.special (0.2-0.3 s of a run)
_CHI2_ISF = {
    1e-6: np.array([
    23.928126976934827, 27.631021115928547, 30.664849706213598, 33.37684158171984, 35.888186879672865,
    38.25833637720969, 40.521831234179864, 42.700913926544274, 44.81093787068782, 46.863046846784385,
    48.86564276320364, 50.825252138874454, 52.747068114203024, 54.63530553003881, 56.49344249977338,
    58.3243900143889, 60.13061423598011, 61.914226716255804, 63.677052285677995, 65.42068103504783,
    67.14650873247304, 68.85576868072236, 70.54955713688595, 72.22885382014432, 73.8945386228681,
    75.54740535230464, 77.18817312479231, 78.81749588585303, 80.43597042049245, 82.04414313704284,
    83.64251584700447, 85.23155071709897, 86.81167453426316, 88.3832823968413, 89.94674092377383,
    91.50239105668832, 93.05055051639779, 94.59151596460697, 96.12556491301818, 97.65295741506304,
    ]),
    1e-3: np.array([
    10.827566170662733, 13.815510557964274, 16.26623619623813, 18.466826952903173, 20.515005652432876,
    22.457744484825323, 24.321886347856854, 26.124481558376143, 27.877164871256575, 29.58829844507442,
    31.26413362023999, 32.90949040736021, 34.52817897487089, 36.12327368039814, 37.69729821835383,
    39.25235479076848, 40.79021670690253, 42.31239633167997, 43.82019596451753, 45.31474661812587,
    46.7970380415613, 48.26794229083519, 49.72823246643151, 51.17859777737739, 52.61965577617283,
    54.051962388576655, 55.47602020574521, 56.892285393353625, 58.30117348979492, 59.703064304429944,
    61.09830608105814, 62.487219057088495, 63.87009852234495, 65.24721746094242, 66.61882884370104,
    67.98516762602424, 69.3464524962412, 70.70288741150503, 72.0546629519878, 73.40195751899103,
    ]),
}


def chi2_isf(dof, p: float):
    """``scipy.special.chdtri(dof, p)`` (``dof`` an int or an int array): from the table of the
    gates' probabilities where it holds them, else from scipy."""
    table = _CHI2_ISF.get(p)
    d = np.asarray(dof)
    if table is not None and d.dtype.kind in "iu" and d.size and 1 <= d.min() and d.max() <= table.size:
        out = table[d - 1]
        return out if d.ndim else np.float64(out)
    from scipy.special import chdtri

    return chdtri(dof, p)


def whitened_cost(residuals: np.ndarray, std: np.ndarray) -> np.ndarray:
    """(N,) sum of (r / std)^2 over the used (finite) residuals of each sample."""
    r = np.atleast_2d(np.asarray(residuals, dtype=float)) / std
    return np.sum(np.where(np.isfinite(r), r * r, 0.0), axis=1)


def gate_order(residuals: np.ndarray, std: np.ndarray, gate: float | None) -> np.ndarray:
    """(N,) the samples beyond the gate: their largest |r_i / std_i| (-1: none), where it exceeds
    ``gate`` and the sample has more than 6 residuals (NaN residuals are unused). Which channel
    the gate then drops is :func:`gate_candidates` / :func:`gate_decide`'s."""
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


def detect_channel_faults(robot: Robot, t, Z, *, xyz_rpy: np.ndarray, settings: FaultSettings = FaultSettings(),
                          sensors: str | None = None, range_bad: np.ndarray | None = None,
                          projection=None) -> FaultReport:
    """Run the range, frozen and slip detectors over a log (see the module docstring).

    ``t`` (N,) s; ``Z`` (N, m) in channel order, NaN = missing. ``xyz_rpy`` (N, 6): least-squares
    solutions of the rows (NaN = unsolved), e.g. batch DK of ``Z`` with the range faults
    removed; the detectors do not solve. ``range_bad``: :func:`range_mask` of this ``Z`` when the
    caller has it already. ``projection``: (rw, q) of :func:`_residual_projection` of ``Z`` with
    the range faults removed at ``xyz_rpy``, when the caller has it (batch DK's kernel leaves
    it). Inputs are not modified.
    """
    Z = np.array(Z, dtype=float)
    if Z.ndim != 2 or Z.shape[1] != robot.n_channels:
        raise ValueError(f"measurements: expected shape (N, {robot.n_channels}) in channel order, got {Z.shape}")
    if sensors is not None:
        Z[:, ~sensor_mask(robot, sensors)] = np.nan
    t = np.asarray(t, dtype=float)
    if t.shape != (Z.shape[0],):
        raise ValueError(f"t: expected {Z.shape[0]} sample times, got shape {t.shape}")
    X = np.asarray(xyz_rpy, dtype=float)
    if X.shape != (Z.shape[0], 6):
        raise ValueError(f"xyz_rpy: expected shape ({Z.shape[0]}, 6), got {X.shape}")
    rng = range_mask(robot, Z) if range_bad is None else np.asarray(range_bad, dtype=bool)
    Zr = np.where(rng, np.nan, Z)
    Zr[np.isinf(Zr)] = np.nan
    if projection is None:
        projection = _residual_projection(robot, Zr, X)
    frz = frozen_mask(robot, t, Zr, X, settings, projection=projection) & ~rng
    Zc = np.where(frz, np.nan, Zr)
    if frz.any():  # the rows that lost a frozen reading: their residuals without it
        rw, q = np.array(projection[0], dtype=float), np.array(projection[1], dtype=float)
        rows = np.flatnonzero(frz.any(axis=1))
        rw[rows], q[rows] = _residual_projection(robot, Zc[rows], X[rows])
        projection = (rw, q)
    slp = slip_mask(robot, t, Zc, X, settings, projection=projection) & np.isfinite(Zc)
    masks = {"range": rng, "frozen": frz, "slip": slp}
    mask = rng | frz | slp
    rw = np.where(slp, np.nan, projection[0])  # the scatter of the readings kept
    return FaultReport(mask, rng, frz, slp, flag_strings(robot.channel_names, masks), tuple(robot.channel_names),
                       gate_scale=gate_scale((rw, projection[1]), settings))
