"""Calibration parameters shared by all samples of a log: layout, names, priors.

The full calibration vector ``c`` of an n-cable robot has P = 3n + 5 entries, in this order
(SI units, radians):

====================  =====  =====================================================================
group                 size   meaning (measured = model + effect)
====================  =====  =====================================================================
``lengths``           n      length offsets o_l (m): z_l = (1 + e_l) l(T) + o_l
``swivels``           n      swivel offsets o_s (rad): z_s = sigma(T) + o_s
``imu``               3      AHRS mounting rotation R_imu = Exp(b), b a rotation vector in the
                             platform frame (rad): the AHRS reports rpy(world_R_platform R_imu)
``imu_delay``         1      AHRS latency d_i (s) against the length encoders: z_i(t) = h_i(T(t - d_i))
``swivel_delay``      1      swivel-encoder latency d_s (s) against the length encoders
``scale``             n      per-winch scale errors e_l (dimensionless, transmission ratio)
====================  =====  =====================================================================

The length encoders are the time reference: a common delay of every stream cannot be told from
the motion itself. ``time`` is an alias of ``imu_delay`` plus ``swivel_delay``.

Every group can be switched on or off. A parameter that is off stays at its prior value. The
prior (value and std) is :data:`DEFAULT_PRIOR_STD` around zero unless a calibration file, or a
``[calibration]`` table of the robot file (see :func:`prior_from_robot_file`), gives one.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cablepose.errors import RobotFileError
from cablepose.files import read_toml
from cablepose.models.calibration_groups import GROUPS, group_slices, parse_groups
from cablepose.models.robot import Robot

__all__ = [
    "GROUPS",
    "DEFAULT_GROUPS",
    "DEFAULT_PRIOR_STD",
    "OBSERVABILITY_LIMIT",
    "Calibration",
    "group_slices",
    "parameter_names",
    "parse_groups",
    "default_prior",
    "prior_from_robot_file",
    "groups_for_sensors",
]

#: Groups estimated by default: everything but the winch scales (enable with ``scale``).
DEFAULT_GROUPS = ("lengths", "swivels", "imu", "imu_delay", "swivel_delay")
#: Weak default priors (std around a zero value), SI. They only regularize: each is several
#: times the largest error the issue's targets expect (2 cm, 2 deg, 1 deg, 10 ms).
DEFAULT_PRIOR_STD = {
    "lengths": 0.05,  # m
    "swivels": np.deg2rad(5.0),  # rad
    "imu": np.deg2rad(5.0),  # rad
    "imu_delay": 0.05,  # s
    "swivel_delay": 0.05,  # s
    "scale": 0.01,  # 1 %
}

#: Observability rule: a parameter is *estimated* only where its posterior (marginal) std is at
#: most ``ratio`` times its prior std AND at most the group's absolute limit; otherwise it is
#: reported unobservable and kept at its prior. ratio 0.5: the data must at least halve the
#: prior's std (carry at least 3/4 of the information). The absolute limits are a quarter of
#: the error sizes the calibration is meant for (2 cm, 2 deg, 1 deg, 10 ms, 0.4 %).
OBSERVABILITY_LIMIT = {
    "ratio": 0.5,
    "lengths": 0.005,  # m
    "swivels": np.deg2rad(0.5),
    "imu": np.deg2rad(0.25),
    "imu_delay": 0.0025,  # s
    "swivel_delay": 0.0025,  # s
    "scale": 0.001,
}


def parameter_names(n: int) -> tuple[str, ...]:
    """Names with units, in vector order: l1_offset_m.., sigma1_offset_rad.., imu_rotvec_{x,y,z}_rad,
    imu_delay_s, swivel_delay_s, l1_scale.."""
    return (tuple(f"l{i + 1}_offset_m" for i in range(n)) + tuple(f"sigma{i + 1}_offset_rad" for i in range(n))
            + ("imu_rotvec_x_rad", "imu_rotvec_y_rad", "imu_rotvec_z_rad", "imu_delay_s", "swivel_delay_s")
            + tuple(f"l{i + 1}_scale" for i in range(n)))


def parameter_groups(n: int) -> np.ndarray:
    """The group name of every entry of the full vector (object array)."""
    out = np.empty(3 * n + 5, dtype=object)
    for g, sl in group_slices(n).items():
        out[sl] = g
    return out


def groups_for_sensors(groups, sensors: str) -> tuple[str, ...]:
    """The groups of the calibration vector that the sensor set can inform at all (e.g. no swivel
    offsets without ``s``; ``tensions``, outside the vector, is left out)."""
    need = {"lengths": "l", "swivels": "s", "imu": "i", "imu_delay": "i", "swivel_delay": "s", "scale": "l"}
    return tuple(g for g in groups if g in need and need[g] in sensors)


@dataclass(frozen=True, eq=False)
class Calibration:
    """Values of the full calibration vector with their std and provenance.

    ``value``/``std`` (P,) SI; ``estimated`` (P,) bool: True only for parameters that the data
    determined (observable under :data:`OBSERVABILITY_LIMIT`); elsewhere ``value`` is the prior
    value and ``std`` the prior std. ``prior_value``/``prior_std`` (P,). ``info``: provenance.
    """

    n_cables: int
    value: np.ndarray
    std: np.ndarray
    estimated: np.ndarray
    prior_value: np.ndarray
    prior_std: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def names(self) -> tuple[str, ...]:
        return parameter_names(self.n_cables)

    def group(self, name: str) -> np.ndarray:
        return self.value[group_slices(self.n_cables)[name]]

    @property
    def unobservable(self) -> tuple[str, ...]:
        """Parameters of estimated groups that the data could not determine."""
        asked = set(self.info.get("groups", ()))
        grp = parameter_groups(self.n_cables)
        return tuple(nm for nm, g, e in zip(self.names, grp, self.estimated) if g in asked and not e)

    def as_prior(self) -> "Calibration":
        """This calibration used as the prior of a new one (values and std carried over)."""
        return replace(self, prior_value=self.value.copy(), prior_std=self.std.copy(),
                       estimated=np.zeros_like(self.estimated), info={"prior_from": self.info.get("source", "")})

    def is_identity(self) -> bool:
        return bool(np.all(self.value == 0.0))


def default_prior(robot: Robot) -> Calibration:
    """Zero calibration with :data:`DEFAULT_PRIOR_STD`."""
    n = robot.n_cables
    P = 3 * n + 5
    std = np.empty(P)
    for g, sl in group_slices(n).items():
        std[sl] = DEFAULT_PRIOR_STD[g]
    return Calibration(n, np.zeros(P), std.copy(), np.zeros(P, dtype=bool), np.zeros(P), std,
                       {"source": "default prior"})


def prior_from_robot_file(robot: Robot) -> Calibration:
    """The default prior, overridden by an optional ``[calibration]`` table of the robot file.

    Keys (all optional; angles in degrees at this edge, one value per cable where per cable):
    ``length_offset_m``, ``length_offset_std_m``, ``swivel_offset_deg``, ``swivel_offset_std_deg``,
    ``imu_rotvec_deg``, ``imu_rotvec_std_deg``, ``imu_delay_s``, ``imu_delay_std_s``,
    ``swivel_delay_s``, ``swivel_delay_std_s``, ``length_scale``, ``length_scale_std``.
    """
    cal = default_prior(robot)
    path = Path(robot.source)
    if not path.is_file():
        return cal
    try:
        table = read_toml(path, f"robot file {path}", RobotFileError).get("calibration")
    except RobotFileError:  # the robot was loaded from it: only a file changed since is unreadable
        return cal
    if not table:
        return cal
    n = robot.n_cables
    sl = group_slices(n)
    value, std = cal.value.copy(), cal.std.copy()
    keys = {"lengths": ("length_offset", "_m", 1.0, n), "swivels": ("swivel_offset", "_deg", np.pi / 180, n),
            "imu": ("imu_rotvec", "_deg", np.pi / 180, 3), "imu_delay": ("imu_delay", "_s", 1.0, 1),
            "swivel_delay": ("swivel_delay", "_s", 1.0, 1), "scale": ("length_scale", "", 1.0, n)}
    for g, (base, unit, conv, size) in keys.items():
        for key, target, positive in ((base + unit, value, False), (base + "_std" + unit, std, True)):
            if key not in table:
                continue
            v = np.atleast_1d(np.asarray(table[key], dtype=float))
            if v.shape != (size,) or not np.all(np.isfinite(v)) or (positive and not np.all(v > 0)):
                raise RobotFileError(f"{path}: calibration.{key}: expected {size} finite "
                                 f"{'positive ' if positive else ''}number(s), got {table[key]!r}")
            target[sl[g]] = v * conv
    return Calibration(n, value, std, cal.estimated, value.copy(), std.copy(), {"source": f"{path} [calibration]"})
