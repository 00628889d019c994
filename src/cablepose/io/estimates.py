"""The estimate table shared by every estimation mode (SPEC section 9).

One row per input sample, in input order: ``t, x, y, z, roll, pitch, yaw, status,
iterations`` then ``mode``, ``cost``, ``grad_norm``, ``step_norm``, ``condition``, the pose
standard deviations ``std_x .. std_yaw`` (from the covariance), and the residuals ``r_<channel>``
(m, rad) at the estimate, and ``message`` (why a row failed). Rows that could not be solved keep ``t`` and carry NaN pose values.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from cablepose.io.logs import POSE_COLUMNS
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy
from cablepose.solvers.uncertainty import pose_std_from_covariance

__all__ = ["estimate_frame", "pose_errors", "error_summary"]


def estimate_frame(
    robot: Robot,
    t,
    xyz_rpy,
    status,
    iterations,
    mode: str,
    *,
    cost=None,
    grad_norm=None,
    step_norm=None,
    condition=None,
    covariance=None,
    residuals=None,
    message=None,
) -> pd.DataFrame:
    t = np.asarray(t, dtype=float)
    N = t.size
    X = np.asarray(xyz_rpy, dtype=float).reshape(N, 6)
    cols: dict[str, object] = {"t": t}
    for k, name in enumerate(POSE_COLUMNS):
        cols[name] = X[:, k]
    cols["status"] = np.array([str(getattr(s, "value", s)) for s in status], dtype=object)
    cols["iterations"] = np.asarray(iterations, dtype=np.int64).reshape(N)
    cols["mode"] = np.full(N, mode, dtype=object)
    for name, v in (("cost", cost), ("grad_norm", grad_norm), ("step_norm", step_norm), ("condition", condition)):
        cols[name] = np.full(N, np.nan) if v is None else np.asarray(v, dtype=float).reshape(N)
    std = np.full((N, 6), np.nan)
    if covariance is not None:
        cov = np.asarray(covariance, dtype=float).reshape(N, 6, 6)
        ok = np.isfinite(X).all(axis=1) & np.isfinite(cov).all(axis=(1, 2))
        if ok.any():
            std[ok] = pose_std_from_covariance(X[ok], cov[ok])
    for k, name in enumerate(POSE_COLUMNS):
        cols[f"std_{name}"] = std[:, k]
    cols["message"] = np.full(N, "", dtype=object) if message is None else np.asarray(message, dtype=object).reshape(N)
    if residuals is not None:
        R = np.asarray(residuals, dtype=float).reshape(N, robot.n_channels)
        for j, name in enumerate(robot.channel_names):
            cols[f"r_{name}"] = R[:, j]
    return pd.DataFrame(cols)


def pose_errors(xyz_rpy_est, xyz_rpy_true) -> tuple[np.ndarray, np.ndarray]:
    """Position error ||p_est - p_true|| (m) and orientation error angle(R_est^T R_true) (rad)."""
    E = np.asarray(xyz_rpy_est, dtype=float).reshape(-1, 6)
    T = np.asarray(xyz_rpy_true, dtype=float).reshape(-1, 6)
    pos = np.linalg.norm(E[:, :3] - T[:, :3], axis=1)
    ang = rotation_angle_between(rotation_from_rpy(E[:, 3:]), rotation_from_rpy(T[:, 3:]))
    return pos, ang


def error_summary(xyz_rpy_est, xyz_rpy_true) -> dict[str, float]:
    """Mean and max position (cm) and orientation (deg) errors over the solved samples."""
    pos, ang = pose_errors(xyz_rpy_est, xyz_rpy_true)
    ok = np.isfinite(pos) & np.isfinite(ang)
    if not ok.any():
        nan = float("nan")
        return {"solved": 0, "mean_pos_cm": nan, "max_pos_cm": nan, "mean_ori_deg": nan, "max_ori_deg": nan}
    return {
        "solved": int(ok.sum()),
        "mean_pos_cm": float(pos[ok].mean() * 100),
        "max_pos_cm": float(pos[ok].max() * 100),
        "mean_ori_deg": float(np.rad2deg(ang[ok].mean())),
        "max_ori_deg": float(np.rad2deg(ang[ok].max())),
    }
