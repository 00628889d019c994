"""The estimate table shared by every estimation mode (the README's "Data files").

One row per input sample, in input order: ``t, x, y, z, roll, pitch, yaw, status,
iterations`` then ``mode``, ``cost``, ``grad_norm``, ``step_norm``, ``condition``, the pose
standard deviations ``std_x .. std_yaw`` (from the covariance), ``message`` (why a row failed,
which channels were dropped), ``flags`` (``;``-separated tokens such as ``dropped:l1`` or
``range:l2``, empty when clean) and the residuals ``r_<channel>`` (m, rad) at the estimate.
Rows that could not be solved keep ``t`` and carry NaN pose values.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from cablepose.io.logs import POSE_COLUMNS
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy
from cablepose.solvers.uncertainty import pose_std_from_covariance

__all__ = ["estimate_frame", "result_frame", "add_flags", "pose_errors", "error_summary", "pose_std"]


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
    flags=None,
    twist=None,
) -> pd.DataFrame:
    t = np.asarray(t, dtype=float)
    N = t.size
    X = np.asarray(xyz_rpy, dtype=float).reshape(N, 6)
    cols: dict[str, object] = {"t": t}
    for k, name in enumerate(POSE_COLUMNS):
        cols[name] = X[:, k]
    text: dict = {}  # status -> string, once per distinct status (an enum's .value per row is slow)
    try:
        cols["status"] = np.array([text[s] if s in text else text.setdefault(s, str(getattr(s, "value", s)))
                                   for s in status], dtype=object)
    except TypeError:  # unhashable status objects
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
    cols["flags"] = (np.full(N, "", dtype=object) if flags is None
                     else np.array(["" if f is None else str(f) for f in np.asarray(flags, dtype=object).reshape(N)],
                                   dtype=object))
    if residuals is not None:
        R = np.asarray(residuals, dtype=float).reshape(N, robot.n_channels)
        for j, name in enumerate(robot.channel_names):
            cols[f"r_{name}"] = R[:, j]
    if twist is not None:  # smoothers: body-frame twist, wx wy wz (rad/s), vx vy vz (m/s)
        W = np.asarray(twist, dtype=float).reshape(N, 6)
        for j, name in enumerate(("wx", "wy", "wz", "vx", "vy", "vz")):
            cols[name] = W[:, j]
    return pd.DataFrame(cols)


def result_frame(robot: Robot, t, result, mode: str) -> pd.DataFrame:
    """The estimate table of any solver result (DK trajectory, batch, window, smoother): the
    optional per-row fields a result lacks (e.g. ``grad_norm`` of a smoother) stay NaN."""
    import inspect

    kw = {}
    accepted = inspect.signature(estimate_frame).parameters
    for name in ("cost", "grad_norm", "step_norm", "condition", "covariance", "residuals", "message", "flags", "twist"):
        if name in accepted and getattr(result, name, None) is not None:
            kw[name] = getattr(result, name)
    return estimate_frame(robot, t, result.xyz_rpy, result.status, result.iterations, mode, **kw)


def pose_std(result) -> np.ndarray:
    """Standard deviations in pose order [x, y, z, roll, pitch, yaw] (m, rad) of a result
    (one sample or stacked), from its covariance in the Pose3 tangent order [omega, v]."""
    X = np.asarray(result.xyz_rpy, dtype=float)
    cov = np.asarray(result.covariance, dtype=float)
    single = X.ndim == 1
    X, cov = X.reshape(-1, 6), cov.reshape(-1, 6, 6)
    std = np.full(X.shape, np.nan)
    ok = np.isfinite(X).all(axis=1) & np.isfinite(cov).all(axis=(1, 2))
    if ok.any():
        std[ok] = pose_std_from_covariance(X[ok], cov[ok])
    return std[0] if single else std


def add_flags(frame: pd.DataFrame, mask, tokens) -> pd.DataFrame:
    """A copy of ``frame`` whose ``flags`` gain ``tokens[j]`` on the rows where ``mask[:, j]``
    (tokens are ``;``-separated and not repeated)."""
    mask = np.asarray(mask, dtype=bool)
    out = frame.copy()
    if "flags" not in out.columns:
        out["flags"] = ""
    if mask.size == 0 or not mask.any():
        return out
    flags = out["flags"].fillna("").astype(str).to_numpy(dtype=object).copy()
    for i in np.flatnonzero(mask.any(axis=1)):
        have = [f for f in flags[i].split(";") if f]
        for j in np.flatnonzero(mask[i]):
            if tokens[j] not in have:
                have.append(tokens[j])
        flags[i] = ";".join(have)
    out["flags"] = flags
    return out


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
