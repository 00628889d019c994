"""The smoothers' last word on each row. A row with a pose that fails the physical
plausibility check of DK (:mod:`cablepose.solvers.plausibility`: an attachment point above its
pulley exit, i.e. the mirror branch, or the platform outside the workspace box) is
``implausible`` with a NaN pose. A ``smoothed`` row is a solution only when the
smoother converged and the row's own marginal std is inside the accuracy limits that per-sample
DK applies (``Termination.max_position_std_m`` / ``max_rotation_std_rad``: 3 std inside
5 cm / 5 deg by default). Otherwise the row keeps its pose and std but becomes
``poorly_determined`` with a flag and a message that say why (issue 7: no confident wrong
answer)."""

from __future__ import annotations

import numpy as np

from cablepose.solvers.termination import ACCURACY_POSITION_M, ACCURACY_ROTATION_RAD, STD_BOUND_K, Status
from cablepose.solvers.termination import std_within_limits

__all__ = ["DEFAULT_MAX_STD", "requalify_rows", "channel_mask_from_flags"]

#: (position m, rotation rad): the default std limits of a ``smoothed`` row, the same as DK's.
DEFAULT_MAX_STD = (ACCURACY_POSITION_M / STD_BOUND_K, ACCURACY_ROTATION_RAD / STD_BOUND_K)


def _append(text: str, note: str, sep: str) -> str:
    return f"{text}{sep}{note}" if text else note


def channel_mask_from_flags(channel_names, flags, kinds=("dropped", "range", "frozen", "slip")) -> np.ndarray:
    """(N, m) bool: the channels that ``flags`` tokens ``kind:channel`` name, for ``kinds``."""
    names = list(channel_names)
    col = {c: j for j, c in enumerate(names)}
    mask = np.zeros((len(flags), len(names)), dtype=bool)
    for i, f in enumerate(flags):
        if not f:
            continue
        for tok in str(f).split(";"):
            kind, _, ch = tok.partition(":")
            if kind in kinds and ch in col:
                mask[i, col[ch]] = True
    return mask


def requalify_rows(status: np.ndarray, covariance: np.ndarray, flags: np.ndarray, message: np.ndarray,
                   converged: bool = True, max_std=DEFAULT_MAX_STD, robot=None, xyz_rpy=None):
    """New (status, flags, message, xyz_rpy) arrays: rows with a pose that ``robot``'s
    plausibility check rejects become ``implausible`` with a NaN pose (flag ``implausible``);
    ``smoothed`` rows whose marginal std exceeds ``max_std`` = (m, rad), or all of them when the
    smoother did not converge, become ``poorly_determined`` (flags ``poorly_determined`` /
    ``not_converged``). The inputs are not modified; ``xyz_rpy`` is returned as given (a copy)
    when ``robot`` is None."""
    status = np.array(status, dtype=object)
    flags = np.array(flags, dtype=object)
    message = np.array(message, dtype=object)
    X = None if xyz_rpy is None else np.array(xyz_rpy, dtype=float)
    if robot is not None and X is not None:
        from cablepose.solvers.plausibility import describe, plausibility_codes

        codes = plausibility_codes(robot, X)
        for i in np.flatnonzero((codes != 0) & np.array([s.has_pose for s in status], dtype=bool)):
            status[i] = Status.IMPLAUSIBLE
            flags[i] = _append(flags[i], "implausible", ";")
            message[i] = _append(message[i], "implausible pose: " + describe(codes[i]), "; ")
            X[i] = np.nan
    smoothed = np.array([s is Status.SMOOTHED for s in status], dtype=bool)
    wide = smoothed & ~std_within_limits(covariance, *max_std)
    cov = np.asarray(covariance, dtype=float).reshape(-1, 6, 6)
    d = np.diagonal(cov, axis1=1, axis2=2)
    for i in np.flatnonzero(wide):
        status[i] = Status.POORLY_DETERMINED
        flags[i] = _append(flags[i], "poorly_determined", ";")
        message[i] = _append(message[i], f"poorly determined: position std {100 * np.sqrt(d[i, 3:].sum()):.3g} cm, "
                                         f"rotation std {np.rad2deg(np.sqrt(d[i, :3].sum())):.3g} deg", "; ")
    if not converged:
        for i in np.flatnonzero(smoothed & ~wide):
            status[i] = Status.POORLY_DETERMINED
            if "not_converged" not in flags[i]:
                flags[i] = _append(flags[i], "not_converged", ";")
    return status, flags, message, X
