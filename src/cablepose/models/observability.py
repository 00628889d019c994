"""Observability of a sensor set at given poses: Fisher information, Cramer-Rao bound, conditioning.

For an unbiased estimator of the pose from one sample's measurements z = h(zeta) + e with
e ~ N(0, Q) (paper eqs. 4-7), the Cramer-Rao bound is the inverse Fisher information
    P_CRB = (J^T Q^-1 J)^-1            (the covariance of eq. 12's Gauss-Newton solution),
with J the Jacobian of h with respect to the Pose3 tangent [omega, v] (body frame, the
perturbation GTSAM's ``Pose3.retract`` applies). The whitened Jacobian Q^-1/2 J is the one
the solvers test for rank deficiency (``Termination.max_condition``).

A channel subset is a boolean mask over ``robot.channel_names`` (see :func:`channel_mask`),
so sets such as "li with roll and pitch only" are expressible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.measurements import predict, sensor_mask
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.models.statics import statics_residual

__all__ = ["channel_mask", "ObservabilityResult", "observability", "DEFAULT_MAX_CONDITION"]

DEFAULT_MAX_CONDITION = 1e6  # the solvers' default rank-deficiency limit (Termination.max_condition)

_ATTITUDE = ("roll", "pitch", "yaw")


def channel_mask(robot: Robot, sensors: str, attitude=_ATTITUDE) -> np.ndarray:
    """Channel mask of a sensor set (letters of ``"sli"``) and, when the set contains ``i``,
    the attitude angles it uses (``attitude``: a subset of roll, pitch, yaw). A set without
    ``i`` plus ``attitude=("yaw",)`` adds the yaw channel alone, e.g. ``channel_mask(robot,
    "sl", attitude=("yaw",))`` for swivels, lengths and a compass."""
    bad = [a for a in attitude if a not in _ATTITUDE]
    if bad:
        raise ValueError(f"attitude: unknown angle(s) {bad}; use a subset of {_ATTITUDE}")
    mask = sensor_mask(robot, sensors)
    n = robot.n_cables
    if "i" in sensors or tuple(attitude) != _ATTITUDE:
        for k, name in enumerate(_ATTITUDE):
            mask[2 * n + k] = name in attitude
    return mask


@dataclass(frozen=True, eq=False)
class ObservabilityResult:
    """Per pose (leading axis N): the bound and the conditioning of one channel subset.

    ``covariance``: P_CRB (N, 6, 6) in the tangent [omega, v] (NaN where rank deficient);
    ``position_bound_m``: sqrt(trace P_vv), the RMS 3-D position error bound;
    ``orientation_bound_rad``: sqrt(trace P_ww), the RMS rotation-angle bound;
    ``position_axis_bound_m``: per world axis x, y, z (N, 3);
    ``condition``: s_max / s_min of the whitened Jacobian (inf where s_min = 0);
    ``singular_values`` (N, 6), descending; ``weakest_direction`` (N, 6): the right singular
    vector of s_min (tangent [omega, v]); ``rank_deficient``: condition above the limit, fewer
    than 6 channels, or an invalid model at the pose; ``valid``: the model is valid at the pose.
    """

    covariance: np.ndarray
    position_bound_m: np.ndarray
    orientation_bound_rad: np.ndarray
    position_axis_bound_m: np.ndarray
    condition: np.ndarray
    singular_values: np.ndarray
    weakest_direction: np.ndarray
    rank_deficient: np.ndarray
    valid: np.ndarray


def observability(robot: Robot, xyz_rpy, mask, max_condition: float = DEFAULT_MAX_CONDITION,
                  statics: bool = False) -> ObservabilityResult:
    """Cramer-Rao bound (J^T Q^-1 J)^-1 and whitened-Jacobian conditioning at N poses.

    ``xyz_rpy``: (N, 6) poses [x, y, z, roll, pitch, yaw] (m, rad); ``mask``: (m,) boolean
    channel mask (:func:`channel_mask`) or a sensor-set string. Q is diagonal with the robot
    file's standard deviations (``robot.channel_std``, Table 3).

    ``statics`` (issue 21): the poses are static equilibria and the estimator knows it: the
    6 unit-noise equilibrium rows of :func:`cablepose.models.statics.statics_residual` (6 - n
    independent equations; noise from the robot file's centre-of-mass std and declared model
    error) join the whitened Jacobian. The bound is then that of the DK with ``statics=True``.
    """
    X = np.atleast_2d(np.asarray(xyz_rpy, dtype=float))
    if X.shape[1] != 6:
        raise ValueError(f"xyz_rpy: expected (N, 6) poses [x, y, z, roll, pitch, yaw], got {X.shape}")
    if isinstance(mask, str):
        mask = channel_mask(robot, mask)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (robot.n_channels,):
        raise ValueError(f"mask: expected {robot.n_channels} channel flags, got shape {mask.shape}")
    N = X.shape[0]
    R = rotation_from_rpy(X[:, 3:])
    pred = predict(robot, R, X[:, :3])
    valid = pred.valid[:, mask].all(axis=1) & np.isfinite(X).all(axis=1)
    Jw = pred.J[:, mask, :] / robot.channel_std[mask][None, :, None]
    if statics:
        st = statics_residual(robot, R, X[:, :3])
        valid &= st.valid
        Jw = np.concatenate([Jw, np.nan_to_num(st.jacobian[:, :6])], axis=1)
    Jw = np.where(valid[:, None, None], Jw, 0.0)
    rows = Jw.shape[1]
    if rows >= 6:
        _, s, Vt = np.linalg.svd(Jw, full_matrices=False)
    else:  # fewer channels than unknowns: pad so the SVD has 6 singular values (the rest are 0)
        pad = np.zeros((N, 6, 6))
        pad[:, :rows] = Jw
        _, s, Vt = np.linalg.svd(pad)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.where(s[:, -1] > 0, s[:, 0] / s[:, -1], np.inf)
    deficient = ~valid | ~(cond <= max_condition) | (mask.sum() + (max(0, 6 - robot.n_cables) if statics else 0) < 6)
    cov = np.full((N, 6, 6), np.nan)
    good = ~deficient
    if good.any():
        inv_s2 = 1.0 / s[good] ** 2
        V = Vt[good].transpose(0, 2, 1)
        cov[good] = np.einsum("nik,nk,njk->nij", V, inv_s2, V)
    var_v_world = np.einsum("nij,njk,nik->ni", R, cov[:, 3:, 3:], R)  # diag(R P_vv R^T)
    return ObservabilityResult(
        covariance=cov,
        position_bound_m=np.sqrt(np.trace(cov[:, 3:, 3:], axis1=1, axis2=2)),
        orientation_bound_rad=np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2)),
        position_axis_bound_m=np.sqrt(var_v_world),
        condition=cond,
        singular_values=s,
        weakest_direction=Vt[:, -1, :],
        rank_deficient=deficient,
        valid=valid,
    )
