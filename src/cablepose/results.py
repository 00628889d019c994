"""Methods every solver result shares (DK, batch, smoothers): its table and its pose-order
std. These tables carry the solvers' own statuses; the final statuses and flags of a run
(``solved``, ``imprecise``, honest std) are set by :func:`cablepose.pipeline.run` only."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from cablepose.io.estimates import pose_std as _pose_std
from cablepose.io.estimates import result_frame

__all__ = ["TableMethods", "one_row_result", "result_mode"]


def result_mode(result) -> str:
    """The mode a result came from: its ``mode`` attribute when it has one, ``"window"`` for a
    :func:`~cablepose.smoothing.window.run_window` result (a SmoothResult whose stop reason
    names the sliding window), ``"smooth"`` for another SmoothResult, else ``"dk"``."""
    mode = getattr(result, "mode", None)
    if isinstance(mode, str):
        return mode
    if type(result).__name__ == "SmoothResult":
        return "window" if str(getattr(result, "stop_reason", "")).startswith("sliding window") else "smooth"
    return "dk"


def one_row_result(result) -> SimpleNamespace:
    """A one-row stacked view of one ``solve_sample`` result (``DKResult``)."""
    one = SimpleNamespace()
    for name in ("xyz_rpy", "covariance", "residuals"):
        setattr(one, name, np.asarray(getattr(result, name))[None])
    one.status = [result.status]
    one.iterations = [result.iterations]
    for name in ("cost", "grad_norm", "step_norm", "condition"):
        setattr(one, name, [getattr(result, name)])
    one.message = [getattr(result, "message", "")]
    return one


class TableMethods:
    """Mixed into the result dataclasses (``DKResult``, ``DKTrajectory``, ``SmoothResult``)."""

    def to_frame(self, robot, t=None, mode=None):
        """The table of this result (the columns ``cablepose estimate`` writes, the solver's
        own statuses)."""
        res = one_row_result(self) if np.asarray(self.xyz_rpy).ndim == 1 else self
        n = len(res.status)
        t = np.arange(n, dtype=float) if t is None else t
        return result_frame(robot, t, res, mode or result_mode(self))

    def pose_std(self) -> np.ndarray:
        """Standard deviations (m, rad) in pose order [x, y, z, roll, pitch, yaw]."""
        return _pose_std(self)
