"""Methods every solver result shares (DK, batch, smoothers): the estimate table the CLI
writes and the pose-order std. Imports are lazy, so the solvers stay light to import."""

from __future__ import annotations

import numpy as np

__all__ = ["TableMethods"]


class TableMethods:
    """Mixed into the result dataclasses (``DKResult``, ``DKTrajectory``, ``SmoothResult``)."""

    def to_frame(self, robot, t=None, mode=None):
        """The estimate table of this result (the columns ``cablepose estimate`` writes)."""
        from cablepose.api import to_frame

        return to_frame(self, robot, t, mode)

    def pose_std(self) -> np.ndarray:
        """Standard deviations (m, rad) in pose order [x, y, z, roll, pitch, yaw]."""
        from cablepose.api import pose_std

        return pose_std(self)
