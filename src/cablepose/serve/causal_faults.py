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

    def _alive_before(self, c: int, s: int) -> bool:
        """The channel changed on at least half of the rows before row s (offline rule)."""
        b = max(0, s - _BEFORE)
        col = np.array([self.hist[r % self.size, c] for r in range(b, s)], dtype=float)
        if np.isfinite(col).all():
            n = s - b - 1
            return n >= 1 and float(np.count_nonzero(np.diff(col) != 0)) / n >= 0.5
        col = col[np.isfinite(col)]
        return col.size >= 2 and (np.diff(col) != 0).mean() >= 0.5

    def update(self, z: np.ndarray) -> np.ndarray:
        """(m,) bool: readings of this row that are frozen so far."""
        z = np.array(z, dtype=float)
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
