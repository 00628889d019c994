"""The groups of the calibration vector of an n-cable robot and their index ranges (standard
library only, so that the run configuration can check ``calib_groups`` without numpy).

Layout of the full vector c (P = 3n + 5 entries): length offsets (n, m), swivel offsets (n,
rad), the AHRS mounting rotation vector (3, rad), the AHRS delay (s), the swivel delay (s), the
winch scale errors (n).

``tensions`` (the load cells of the measured tensions, issue 21: their stream's delay and their
offsets) is a group outside that vector: the kinematic model does not use the load cells, so it
is solved after the others, the delay from the Newton-Euler balance at the smoother's poses
(``cablepose.calibration.tension_delay``), the offsets from the wrench balance at the calibrated
poses (``cablepose.calibration.tension_offsets``), and kept in the calibration's info
(``[tension_delay]`` and ``[tension_offset]`` of a calibration file). It is asked by name (``all``
stays the vector's groups)."""

from __future__ import annotations

from cablepose.errors import OptionError

__all__ = ["GROUPS", "GROUP_ALIASES", "TENSION_GROUPS", "DEFAULT_SELF_CALIBRATION_MODES", "group_slices",
           "parse_groups", "vector_groups"]

GROUPS = ("lengths", "swivels", "imu", "imu_delay", "swivel_delay", "scale")
#: groups outside the calibration vector (module docstring)
TENSION_GROUPS = ("tensions",)
#: names that stand for several groups
GROUP_ALIASES = {"time": ("imu_delay", "swivel_delay"), "offsets": ("lengths", "swivels"), "all": GROUPS}
#: the estimation modes that may self-calibrate by default (the smoothers; the rule is
#: :func:`cablepose.calibration.selfcal.default_self_calibration`). Here, below the calibration
#: package, so that the pipeline of any other mode need not import it (about 50 ms of a dk run)
DEFAULT_SELF_CALIBRATION_MODES = ("smooth", "window")


def group_slices(n: int) -> dict[str, slice]:
    """Index ranges of the groups in the full vector of an n-cable robot."""
    return {
        "lengths": slice(0, n),
        "swivels": slice(n, 2 * n),
        "imu": slice(2 * n, 2 * n + 3),
        "imu_delay": slice(2 * n + 3, 2 * n + 4),
        "swivel_delay": slice(2 * n + 4, 2 * n + 5),
        "scale": slice(2 * n + 5, 3 * n + 5),
    }


def parse_groups(spec, what: str = "calibration groups") -> tuple[str, ...]:
    """Group names, in vector order, from a comma-separated string or a sequence; aliases
    ``time``, ``offsets``, ``all``. An unknown name is an ``OptionError`` (``"<what>: unknown
    group ..."``; no prefix for an empty ``what``)."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for it in (str(s).strip() for s in items):
        if not it:
            continue
        if it in GROUP_ALIASES:
            out.extend(GROUP_ALIASES[it])
        elif it in GROUPS or it in TENSION_GROUPS:
            out.append(it)
        else:
            head = f"{what}: " if what else ""
            raise OptionError(f"{head}unknown group {it!r}; use {', '.join(GROUPS + TENSION_GROUPS)} or "
                              f"{', '.join(GROUP_ALIASES)}")
    return tuple(g for g in GROUPS + TENSION_GROUPS if g in out)


def vector_groups(groups) -> tuple[str, ...]:
    """The groups of the calibration vector among ``groups`` (``tensions`` left out)."""
    return tuple(g for g in groups if g in GROUPS)
