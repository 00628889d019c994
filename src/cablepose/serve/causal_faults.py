"""Causal (streaming) parts of the fault detection of :mod:`cablepose.solvers.faults`.

The range rule (:func:`cablepose.solvers.faults.length_ranges`) is per sample, so the stream
applies it exactly as ``estimate`` does (:class:`CausalRange`). The per-sample fault gate is run
by the estimator itself, as in ``solve_trajectory``. Not causal, so not in the stream:

- **frozen** (``faults.frozen_mask``): it judges whole runs of identical readings against the
  motion the poses of a plain DK pass over the log show (10th to 90th percentile over the run,
  the channel with the largest score removed first);
- **slip** (``faults.slip_mask``): it compares 0.5 s windows on both sides of a step.

A frozen or slipped reading that the motion takes beyond the gate (4 sigma) is still dropped
by the gate, row by row.
"""

from __future__ import annotations

import numpy as np

from cablepose.models.robot import Robot
from cablepose.solvers.faults import length_ranges

__all__ = ["CausalRange"]


class CausalRange:
    """Per-sample range rule on the cable lengths (identical to ``faults.range_mask`` row by row)."""

    def __init__(self, robot: Robot):
        self.n = robot.n_cables
        self.m = robot.n_channels
        lim = length_ranges(robot)
        self.lo, self.hi = np.ascontiguousarray(lim[:, 0]), np.ascontiguousarray(lim[:, 1])
        try:  # the per-packet quick test compiled (numba optional)
            from cablepose.solvers.serve_kernel import out_of_range
        except ImportError:  # pragma: no cover - numba missing
            out_of_range = None
        self._compiled = out_of_range

    def __call__(self, z: np.ndarray) -> np.ndarray:
        out = np.zeros(self.m, dtype=bool)
        L = z[: self.n]
        out[: self.n] = (L < self.lo) | (L > self.hi)  # False for NaN (no reading; comparisons do not warn)
        return out

    def any(self, z: np.ndarray) -> bool:
        """Whether a length is out of range (the per-packet quick test)."""
        if self._compiled is not None and z.dtype == np.float64 and z.flags.c_contiguous:
            return self._compiled(z, self.lo, self.hi)
        L = z[: self.n]
        return bool(((L < self.lo) | (L > self.hi)).any())
