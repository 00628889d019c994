"""A channel rejected on most rows is a finding about the setup, not a filter.

When the fault detectors or the residual gate reject a channel on more than ``min_share`` of the
rows where it could be judged (a reading and a pose; at least ``MIN_ROWS`` rows) (range, frozen, slip, ``dropped``
or ``suspect``), the channel is more likely wrong as a whole
than faulty on that many rows: a sign, an offset (the zero of a relative encoder, a home
value), a unit, a scale (a winch transmission ratio) or a mapping of the log's columns, or a
calibration to run. :func:`channel_findings` says so once per channel and log, with the likely
causes tested on the rejected rows against the model at the estimated poses (which those rows
were solved without the channel):

- ``sign``: the readings match minus the model (rms of z + h well below that of z - h);
- ``offset``: z - h is nearly constant (its median beyond 3 std and its scatter small beside it);
- ``unit``: z / h is near a unit factor (1000, 100, 10, 180/pi, or their inverses);
- ``scale``: z / h is a constant other than 1 (lengths: a transmission ratio);
- ``mapping``: the readings match another channel's model better than their own;
- otherwise ``noise``: readings scattered beyond their std (the robot file's std, the geometry,
  or a calibration: ``cablepose calibrate``).

Plain functions of arrays (readings, poses, a rejected mask); the CLI reads the mask from the
estimate table's ``flags`` (:func:`rejected_from_flags`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.measurements import predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy, wrap_angle
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.termination import set_b, status_mask

__all__ = ["ChannelFinding", "channel_findings", "table_findings", "rejected_from_flags", "REJECT_KINDS", "DEFAULT_MIN_SHARE"]

#: Flag kinds that reject a channel's reading on a row (``suspect``: beyond the gate but kept, or the
#: best single explanation of a row refused as ``inconsistent``).
REJECT_KINDS = ("range", "frozen", "slip", "dropped", "suspect")
#: A channel rejected on more than this share of the rows is a finding.
DEFAULT_MIN_SHARE = 0.5
#: ... and on at least this many rows (a short log with one dropped spike is no finding).
MIN_ROWS = 10
_UNITS = {"mm (x1000)": 1e3, "cm (x100)": 1e2, "dm (x10)": 1e1, "degrees (x57.3)": 180.0 / np.pi,
          "km (x0.001)": 1e-3, "x0.01": 1e-2, "x0.1": 1e-1, "radians read as degrees (x0.0175)": np.pi / 180.0}


@dataclass(frozen=True)
class ChannelFinding:
    channel: str
    share: float  # of the rows with its reading and a pose (or rejected) on which it was rejected
    rows: int
    causes: tuple[str, ...]  # most likely first

    def message(self) -> str:
        return (f"channel {self.channel} rejected on {100 * self.share:.1f}% of the rows it could be judged on "
                f"({self.rows}); "
                f"likely cause: {'; or '.join(self.causes)}")

    def as_dict(self) -> dict:
        return {"channel": self.channel, "share": self.share, "rows": self.rows, "causes": list(self.causes)}


def rejected_from_flags(robot: Robot, flags, kinds=REJECT_KINDS) -> np.ndarray:
    """(N, m) bool: the readings a ``flags`` column (``;``-separated ``kind:channel`` tokens)
    says were rejected."""
    names = {c: j for j, c in enumerate(robot.channel_names)}
    flags = list(flags)
    out = np.zeros((len(flags), robot.n_channels), dtype=bool)
    for i, f in enumerate(flags):
        if not isinstance(f, str) or not f:
            continue
        for tok in f.split(";"):
            kind, _, ch = tok.partition(":")
            if kind in kinds and ch in names:
                out[i, names[ch]] = True
    return out


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if np.size(x) else float("nan")


def _causes(robot: Robot, c: int, z: np.ndarray, H: np.ndarray) -> list[str]:
    """Likely causes of channel c's readings z (K,) against the model H (K, m) at the poses: each
    explanation with the rms it leaves, those within twice the best one's, best first."""
    name = robot.channel_names[c]
    std = float(robot.channel_std[c])
    angle = c >= robot.n_cables
    unit = "deg" if angle else "mm"
    scale_out = 180.0 / np.pi if angle else 1e3
    h = H[:, c]
    e = wrap_angle(z - h) if angle else z - h
    r_e = _rms(e)
    found: list[tuple[float, str]] = []
    if angle:
        r_sign = _rms(wrap_angle(z + h))
        if r_sign < 0.3 * r_e and r_sign < 5 * std:
            found.append((r_sign, f"sign: {name} reads minus the model ({r_sign * scale_out:.2g} {unit} rms flipped, "
                                  f"{r_e * scale_out:.2g} {unit} as is): flip its sign in the log-format file"))
    med = float(np.median(e))
    spread = 1.4826 * float(np.median(np.abs(e - med)))
    if abs(med) > 3 * std and spread < abs(med) / 3:
        found.append((spread, f"offset: {name} is {med * scale_out:+.3g} {unit} off the model on every row "
                              f"(scatter {spread * scale_out:.2g} {unit}): a zero or home value; run cablepose "
                              f"calibrate (or set its offset in the log-format file)"))
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = z / h
    ok = np.isfinite(ratio) & (np.abs(h) > 1e-6)
    if ok.sum() >= 3:
        k = float(np.median(ratio[ok]))
        fit = _rms(z[ok] - k * h[ok])
        for label, f in _UNITS.items():
            if (angle == ("degree" in label or "radians" in label)) and abs(k / f - 1) < 0.05:
                found.append((fit, f"unit: {name} reads {k:.4g} x the model: {label}; set its unit (--units or "
                                   f"the log-format file)"))
                break
        else:
            if not angle and abs(k - 1) > 0.005 and fit < 0.3 * r_e:
                found.append((fit, f"scale: {name} reads {k:.4f} x the model (a winch transmission ratio off by "
                                   f"{100 * (k - 1):+.2g}%): run cablepose calibrate or fix the ratio"))
    group = range(robot.n_cables) if not angle else range(robot.n_cables, robot.n_channels)
    for j in group:
        if j == c:
            continue
        rj = _rms(wrap_angle(z - H[:, j]) if angle else z - H[:, j])
        if rj < 0.3 * r_e and rj < 5 * std:
            found.append((rj, f"mapping: {name}'s readings match the model of {robot.channel_names[j]} "
                              f"({rj * scale_out:.2g} {unit} rms): check the column mapping"))
    if not found:
        return [f"noise or a model error: {name} is {r_e * scale_out:.2g} {unit} rms off the model, "
                f"{r_e / std:.1f} x its std: check its std in the robot file, the geometry, or run cablepose calibrate"]
    found.sort(key=lambda f: f[0])
    best = found[0][0]
    return [text for fit, text in found if fit <= 2.0 * best + 1e-12]


def _model_without(robot: Robot, Z: np.ndarray, X: np.ndarray, rej: np.ndarray, c: int, rows: np.ndarray,
                   H: np.ndarray) -> np.ndarray:
    """(rows.sum(), m) the model at the rows' poses solved again without channel c and the
    readings rejected with it (from the estimated poses): a row refused as ``inconsistent`` keeps
    every reading, so its pose leans towards the wrong one (a 3 cm offset looked like 3 mm).
    Rows that do not solve keep the model at their estimated pose."""
    Zr = np.where(rej[rows], np.nan, Z[rows])
    Zr[:, c] = np.nan
    sol = solve_batch(robot, Zr, set_b(robot, 3.0), X[rows], covariance=False, plausibility=None, faults=None)
    Hr = np.array(H[rows], copy=True)
    good = status_mask(sol.status, "ok") & np.isfinite(sol.xyz_rpy).all(axis=1)
    if good.any():
        Xg = np.asarray(sol.xyz_rpy)[good]
        Hr[good] = predict(robot, rotation_from_rpy(Xg[:, 3:]), Xg[:, :3]).h
    return Hr


def channel_findings(robot: Robot, Z: np.ndarray, xyz_rpy: np.ndarray, rejected: np.ndarray,
                     min_share: float = DEFAULT_MIN_SHARE) -> list[ChannelFinding]:
    """One :class:`ChannelFinding` per channel rejected on more than ``min_share`` of the rows.

    ``Z`` (N, m) the log's readings (SI, channel order, NaN = missing); ``xyz_rpy`` (N, 6) the
    estimated poses (NaN = unsolved); ``rejected`` (N, m) bool (e.g. :func:`rejected_from_flags`).
    The causes are tested on the rejected rows with a pose and a finite reading (module
    docstring); with none, the cause says the channel could not be compared with the model.
    Inputs are not modified.
    """
    Z = np.asarray(Z, dtype=float)
    X = np.asarray(xyz_rpy, dtype=float)
    rej = np.asarray(rejected, dtype=bool)
    N = Z.shape[0]
    if N == 0:
        return []
    posed = np.isfinite(X).all(axis=1)
    # the share among the rows where a verdict was possible: a reading, and a pose (solved without it)
    judged = (np.isfinite(Z) & posed[:, None]) | rej
    share = rej.sum(axis=0) / np.maximum(judged.sum(axis=0), 1)
    hit = np.flatnonzero((share > min_share) & (rej.sum(axis=0) >= MIN_ROWS))
    if not hit.size:
        return []
    H = np.full(Z.shape, np.nan)
    if posed.any():
        H[posed] = predict(robot, rotation_from_rpy(X[posed, 3:]), X[posed, :3]).h
    out = []
    for c in hit:
        rows = rej[:, c] & posed & np.isfinite(Z[:, c]) & np.isfinite(H).all(axis=1)
        if rows.sum() >= 3:
            causes = _causes(robot, int(c), Z[rows, c], _model_without(robot, Z, X, rej, int(c), rows, H))
        else:
            causes = ["too few solved rows to compare it with the model: check the channel's wiring, unit and sign"]
        out.append(ChannelFinding(robot.channel_names[c], float(share[c]), int(rej[:, c].sum()), tuple(causes)))
    return out


def table_findings(robot: Robot, Z: np.ndarray, frame, min_share: float = DEFAULT_MIN_SHARE) -> list[ChannelFinding]:
    """:func:`channel_findings` of an estimate table (columns x, y, z, roll, pitch, yaw, flags)
    of the log whose readings are ``Z``."""
    X = np.column_stack([np.asarray(frame[c], dtype=float) for c in ("x", "y", "z", "roll", "pitch", "yaw")])
    flags = frame["flags"] if "flags" in frame else [""] * len(X)
    return channel_findings(robot, Z, X, rejected_from_flags(robot, flags), min_share)
