"""Parameter objects of the solvers' entry points (GTSAM's params-object style).

Each entry point takes its settings as one frozen dataclass (``params=``): the defaults live
here only, :mod:`cablepose.pipeline` builds the objects from :class:`cablepose.config.Config`,
and a result can say exactly what it was solved with. Keyword arguments of the same names are
a shorthand for ``dataclasses.replace(params, name=value)`` (``solve_batch(robot, Z, term,
sensors="li")``); an unknown name is a ``TypeError`` that lists the fields.

- :class:`DKParams`: :func:`cablepose.solvers.dk.solve_trajectory` (per-sample DK, paper
  eq. 12 under ITCs 1-5);
- :class:`BatchParams`: :func:`cablepose.solvers.batch.solve_batch` (every row at once);
- the smoothers' :class:`~cablepose.smoothing.params.SmootherParams` and
  :class:`~cablepose.smoothing.params.WindowParams` live in the smoothing layer.

The data (robot, measurements, times, tensions, the first guess) and the progress switch are
arguments of the call, not parameters.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping, TypeVar

from cablepose.solvers.faults import FaultSettings
from cablepose.solvers.plausibility import PlausibilityCheck
from cablepose.solvers.robust import DEFAULT_LOSS

__all__ = ["Params", "DKParams", "BatchParams", "resolve_params"]

P = TypeVar("P", bound="Params")


@dataclass(frozen=True)
class Params:
    """Base of the parameter objects: :meth:`replace` with field-name checking."""

    def replace(self: P, **changes: Any) -> P:
        """A copy with ``changes``; an unknown name is a ``TypeError`` listing the fields."""
        return resolve_params(type(self), self, changes, f"{type(self).__name__}.replace")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


def resolve_params(cls: type[P], params: P | None, options: Mapping[str, Any], where: str) -> P:
    """``params`` (default ``cls()``) with the keyword ``options`` of an entry point applied."""
    base = cls() if params is None else params
    if not isinstance(base, cls):
        raise TypeError(f"{where}(): params must be a {cls.__name__}, got {type(params).__name__}")
    if not options:
        return base
    names = cls.field_names()
    for key in options:
        if key not in names:
            raise TypeError(f"{where}() got an unexpected keyword argument {key!r}; the parameters of "
                            f"{cls.__name__} are: {', '.join(names)}")
    return dataclasses.replace(base, **options)


@dataclass(frozen=True)
class DKParams(Params):
    """Per-sample DK (:func:`cablepose.solvers.dk.solve_trajectory`).

    ``sensors``: the sensor set (``sli``, ``li``, ``sl`` ..., None: every channel);
    ``covariance``: each solution's 6x6 covariance; ``grouping``: ``jacobian`` (one factor per
    sample and sensor type) or ``channel``; ``plausibility`` (None: off): the physical check
    that re-seeds implausible solutions; ``loss``: robust loss per channel (``none``, ``huber``,
    ``cauchy``); ``faults`` (None: off): the log-wide fault detectors and the per-sample gate;
    ``engine``: ``gtsam`` or None (the compiled Gauss-Newton when numba is importable);
    ``statics``: the statics rows in every sample (issue 21); ``statics_motion``: their noise also
    counts each row's inertial wrench, from the motion its neighbours' readings show
    (:func:`cablepose.models.statics.statics_motion_sigmas`; ``statics="auto"``); ``tensions``: the measured
    tensions' wrench-balance rows in every sample (issue 21; the tensions are data: the call's
    ``tensions=`` argument)."""

    sensors: str | None = None
    covariance: bool = True
    grouping: str = "jacobian"
    plausibility: PlausibilityCheck | None = field(default_factory=PlausibilityCheck)
    loss: Any = DEFAULT_LOSS
    faults: FaultSettings | None = field(default_factory=FaultSettings)
    engine: str | None = None
    statics: bool = False
    statics_motion: bool = False
    tensions: bool = False


@dataclass(frozen=True)
class BatchParams(Params):
    """Batch DK (:func:`cablepose.solvers.batch.solve_batch`): :class:`DKParams`' ``sensors``,
    ``covariance``, ``plausibility``, ``loss``, ``faults``, ``statics``, ``statics_motion``, and
    ``guess_method`` / ``guess_stride`` (the rows' first guesses when none are given:
    ``decimated`` or ``imu``), ``workers`` (threads over row blocks; None: the cores, at most 4)
    and ``kernel`` (``numba``, ``numpy``, ``gtsam``; None: numba when importable)."""

    sensors: str | None = None
    covariance: bool = True
    guess_method: str = "decimated"
    guess_stride: int = 50
    workers: int | None = None
    plausibility: PlausibilityCheck | None = field(default_factory=PlausibilityCheck)
    loss: Any = DEFAULT_LOSS
    faults: FaultSettings | None = field(default_factory=FaultSettings)
    kernel: str | None = None
    statics: bool = False
    statics_motion: bool = False
    tensions: bool = False
