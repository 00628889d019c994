"""Causal (streaming) twins of the log-wide fault detectors of :mod:`cablepose.solvers.faults`.

Offline, a reading is *frozen* when it lies in a run of at least ``frozen_min_run`` identical
consecutive readings while another channel of the same sensor moved (by more than
``frozen_move_sigma`` of its std over the run, or changed on at least half of the run's rows)
and the channel itself changed on at least half of the 50 rows before the run. Offline the whole
run is flagged, its first rows included; a stream cannot know that yet. :class:`CausalFrozen`
applies the same rule to the run *so far*: a reading is flagged from the ``frozen_min_run``-th row
of its run on, when the rule holds over the run's rows up to it. The range rule
(:func:`cablepose.solvers.faults.length_ranges`) is per sample and so the same in both.

Not here: the slip detector (it compares 0.5 s windows on both sides of a step, so it needs
0.5 s of the future); the per-sample fault gate catches the larger slips.
"""

from __future__ import annotations

import numpy as np

from cablepose.models.robot import Robot
from cablepose.solvers.faults import FaultSettings, length_ranges

__all__ = ["CausalFrozen", "CausalRange"]

try:  # the compiled step (the same rule, row for row; tested equal to the numpy one)
    import numba
except ImportError:  # pragma: no cover - numba is optional
    numba = None

_BEFORE = 50  # rows before a run that tell whether the channel was live (as offline)


class CausalRange:
    """Per-sample range rule on the cable lengths (identical to ``faults.range_mask`` row by row)."""

    def __init__(self, robot: Robot):
        self.n = robot.n_cables
        self.m = robot.n_channels
        lim = length_ranges(robot)
        self.lo, self.hi = lim[:, 0], lim[:, 1]

    def __call__(self, z: np.ndarray) -> np.ndarray:
        out = np.zeros(self.m, dtype=bool)
        L = z[: self.n]
        with np.errstate(invalid="ignore"):
            out[: self.n] = np.isfinite(L) & ((L < self.lo) | (L > self.hi))
        return out


class CausalFrozen:
    """Streaming frozen-reading detector (module docstring); ``update(z)`` per row, in order."""

    def __init__(self, robot: Robot, settings: FaultSettings = FaultSettings()):
        self.settings = settings
        self.m = robot.n_channels
        self.std = robot.channel_std
        self.groups = [np.arange(sl.start, sl.stop) for sl in robot.channel_slices().values()
                       if sl.stop - sl.start >= 2]
        self.reset()

    def reset(self) -> None:
        m = self.m
        self.row = -1
        self.prev = np.full(m, np.nan)
        self.changes = np.zeros(m, dtype=np.int64)  # rows r >= 1 so far with z[r] != z[r-1] (NaN counts)
        self.run_start = np.zeros(m, dtype=np.int64)
        self.alive = np.zeros(m, dtype=np.int8)  # -1 not judged yet, 0 no, 1 yes (judged once per run)
        self.size = _BEFORE + int(self.settings.frozen_min_run) + 2
        self.hist = np.full((self.size, m), np.nan)  # the last rows (ring buffer)
        # per channel c: the others' running min / max (whitened) and change counts since c's run start
        self.lo = np.full((m, m), np.nan)
        self.hi = np.full((m, m), np.nan)
        self.changes_at_start = np.zeros((m, m), dtype=np.int64)
        self.group_of = {int(c): g[g != c] for g in self.groups for c in g}
        self.group_id = np.full(m, -1, dtype=np.int64)
        for k, g in enumerate(self.groups):
            self.group_id[g] = k

    def _alive_before(self, c: int, s: int) -> bool:
        """The channel changed on at least half of the rows before row s (offline rule)."""
        b = max(0, s - _BEFORE)
        col = np.array([self.hist[r % self.size, c] for r in range(b, s)], dtype=float)
        if np.isfinite(col).all():
            n = s - b - 1
            return n >= 1 and float(np.count_nonzero(np.diff(col) != 0)) / n >= 0.5
        col = col[np.isfinite(col)]
        return col.size >= 2 and (np.diff(col) != 0).mean() >= 0.5

    def update(self, z: np.ndarray, engine: str | None = None) -> np.ndarray:
        """(m,) bool: readings of this row that are frozen so far. ``engine``: ``"numba"``
        (compiled; default when importable) or ``"numpy"`` (the reference)."""
        z = np.array(z, dtype=float)
        if engine != "numpy" and numba is not None:
            out = np.zeros(self.m, dtype=np.bool_)
            self.row += 1
            _step()(z, self.std, self.group_id, self.prev, self.changes, self.run_start, self.alive, self.lo, self.hi,
                    self.changes_at_start, self.hist, self.row, int(self.settings.frozen_min_run),
                    float(self.settings.frozen_move_sigma), out)
            return out
        self.row += 1
        i = self.row
        W = z / self.std
        if i > 0:
            self.changes += z != self.prev
            new_run = ~((z == self.prev) & np.isfinite(z))
        else:
            new_run = np.ones(self.m, dtype=bool)
        if new_run.any():
            self.run_start[new_run] = i
            self.alive[new_run] = -1
            self.lo[new_run] = W
            self.hi[new_run] = W
            self.changes_at_start[new_run] = self.changes
        cont = ~new_run
        out = np.zeros(self.m, dtype=bool)
        if cont.any():
            with np.errstate(invalid="ignore"):
                self.lo[cont] = np.fmin(self.lo[cont], W)
                self.hi[cont] = np.fmax(self.hi[cont], W)
            length = i - self.run_start + 1
            for c in np.flatnonzero(cont & (length >= self.settings.frozen_min_run)):
                oth = self.group_of.get(int(c))
                if oth is None:
                    continue
                if self.alive[c] < 0:  # judged once, when the run becomes long enough (rows before it kept)
                    s = int(self.run_start[c])
                    self.alive[c] = int(s > 0 and self._alive_before(int(c), s))
                if not self.alive[c]:
                    continue
                with np.errstate(invalid="ignore"):
                    moved = self.hi[c, oth] - self.lo[c, oth]
                moved = np.where(np.isnan(moved), 0.0, moved)
                changing = (self.changes[oth] - self.changes_at_start[c, oth]) / (length[c] - 1)
                out[c] = bool(moved.max(initial=0.0) > self.settings.frozen_move_sigma or changing.max() >= 0.5)
        self.hist[i % self.size] = z
        self.prev = z
        return out


_COMPILED = []


def _step():
    """The compiled row step (compiled at the first use, cached on disk)."""
    if _COMPILED:
        return _COMPILED[0]

    @numba.njit(cache=True, nogil=True)
    def alive_before(hist, c, s):
        size = hist.shape[0]
        b = max(0, s - _BEFORE)
        k = s - b
        col = np.empty(k)
        full = True
        for r in range(b, s):
            v = hist[r % size, c]
            col[r - b] = v
            if not np.isfinite(v):
                full = False
        if full:
            n = k - 1
            if n < 1:
                return False
            cnt = 0
            for q in range(1, k):
                if col[q] != col[q - 1]:
                    cnt += 1
            return cnt / n >= 0.5
        fin = col[np.isfinite(col)]
        if fin.size < 2:
            return False
        cnt = 0
        for q in range(1, fin.size):
            if fin[q] != fin[q - 1]:
                cnt += 1
        return cnt / (fin.size - 1) >= 0.5

    @numba.njit(cache=True, nogil=True)
    def step(z, std, grp, prev, changes, run_start, alive, lo, hi, cas, hist, i, min_run, move_sigma, out):
        m = z.size
        W = z / std
        if i > 0:
            for c in range(m):
                if z[c] != prev[c]:
                    changes[c] += 1
        for c in range(m):
            new = not (i > 0 and z[c] == prev[c] and np.isfinite(z[c]))
            if new:
                run_start[c] = i
                alive[c] = -1
                for k in range(m):
                    lo[c, k] = W[k]
                    hi[c, k] = W[k]
                    cas[c, k] = changes[k]
                continue
            for k in range(m):
                w = W[k]
                if np.isnan(lo[c, k]) or w < lo[c, k]:
                    if not np.isnan(w):
                        lo[c, k] = w
                if np.isnan(hi[c, k]) or w > hi[c, k]:
                    if not np.isnan(w):
                        hi[c, k] = w
            length = i - run_start[c] + 1
            if length < min_run or grp[c] < 0:
                continue
            if alive[c] < 0:
                s = run_start[c]
                alive[c] = 1 if (s > 0 and alive_before(hist, c, s)) else 0
            if alive[c] == 0:
                continue
            moved = 0.0
            changing = 0.0
            for k in range(m):
                if k == c or grp[k] != grp[c]:
                    continue
                d = hi[c, k] - lo[c, k]
                if not np.isnan(d) and d > moved:
                    moved = d
                share = (changes[k] - cas[c, k]) / (length - 1)
                if share > changing:
                    changing = share
            out[c] = moved > move_sigma or changing >= 0.5
        size = hist.shape[0]
        for c in range(m):
            hist[i % size, c] = z[c]
            prev[c] = z[c]

    _COMPILED.append(step)
    return step
