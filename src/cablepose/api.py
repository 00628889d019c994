"""The Python entry point that mirrors the command line.

``cablepose.estimate(log, robot=None, mode="dk", **options)`` returns exactly the estimate
table ``cablepose estimate`` writes (same columns, statuses, flags), for a log path or a
:class:`cablepose.io.Log`. ``options`` are the command's options with underscores
(``sensors="li"``, ``k_sigma=3``, ``units="lengths=mm"``, ``log_format="irma_lab"``, ``lag=2``),
validated by the same rules as on the command line.

Result objects of the solvers become tables with :func:`to_frame`; :func:`pose_std` gives the
standard deviations in pose order [x, y, z, roll, pitch, yaw] (the covariances are in the Pose3
tangent order [omega, v]).
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["estimate", "to_frame", "pose_std", "estimate_options"]


def _estimate_parser():
    from cablepose.cli import build_parser
    from cablepose.cli import estimate as est_cli

    build_parser("estimate")
    return est_cli._PARSER[0]


def estimate_options(**options) -> argparse.Namespace:
    """The estimate command's options with its defaults, ``options`` applied and validated."""
    from cablepose.cli.common import ConfigError
    from cablepose.cli.estimate import _convert

    parser = _estimate_parser()
    actions = {a.dest: a for a in parser._actions}
    args = parser.parse_args(["<api>"])
    for key, value in options.items():
        dest = key.replace("-", "_")
        if dest not in actions or dest in ("log", "help", "out", "out_dir", "out_format", "jobs", "plot", "config"):
            valid = sorted(d for d in actions if d not in ("log", "help", "out", "out_dir", "out_format", "jobs",
                                                           "plot", "config"))
            raise TypeError(f"estimate(): unknown option {key!r}; valid: {', '.join(valid)}")
        if value is None:
            setattr(args, dest, None)
            continue
        if isinstance(value, (tuple,)):
            value = list(value)
        try:
            setattr(args, dest, _convert(actions[dest], value, f"estimate(): {key}"))
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
    from cablepose.cli.estimate import _validate

    _validate(args)
    return args


def estimate(log, robot=None, mode: str = "dk", **options):
    """Estimate every sample of ``log`` (a path, or a :class:`cablepose.io.Log`); returns the
    estimate table as a pandas DataFrame, the same as ``cablepose estimate LOG --out ...``
    writes. ``robot``: a :class:`cablepose.models.robot.Robot`, a robot TOML path, or None (the
    shipped prototype). Progress bars are off unless ``quiet=False``."""
    from cablepose.cli.estimate import estimate_table, read_input_log
    from cablepose.io.logs import Log, require_sensors
    from cablepose.models.robot import Robot, load_robot

    options.setdefault("quiet", True)
    args = estimate_options(mode=mode, **options)
    robot = robot if isinstance(robot, Robot) else load_robot(robot)
    if not isinstance(log, Log):
        p = Path(log)
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file")
        log = read_input_log(p, robot, args)
    require_sensors(log, robot, args.sensors)
    frame, _, _ = estimate_table(robot, log, args)
    return frame


def to_frame(result, robot, t=None, mode: str | None = None):
    """The estimate table of a solver result (``solve_trajectory``, ``solve_batch``,
    ``smooth_trajectory``, ``run_window``, or one ``solve_sample`` result). ``t`` defaults to
    the row index; ``mode`` to the kind of result."""
    import numpy as np

    from cablepose.io.estimates import result_frame

    X = np.asarray(result.xyz_rpy, dtype=float)
    single = X.ndim == 1
    if single:  # one DKResult: a one-row table
        class _One:
            pass

        one = _One()
        for name in ("xyz_rpy", "covariance", "residuals"):
            setattr(one, name, np.asarray(getattr(result, name))[None])
        one.status = [result.status]
        one.iterations = [result.iterations]
        for name in ("cost", "grad_norm", "step_norm", "condition"):
            setattr(one, name, [getattr(result, name)])
        one.message = [getattr(result, "message", "")]
        result = one
    n = len(result.status)
    t = np.arange(n, dtype=float) if t is None else t
    if mode is None:
        mode = {"DKTrajectory": "dk", "SmoothResult": "smooth", "WindowResult": "window"}.get(
            type(result).__name__, "dk")
    return result_frame(robot, t, result, mode)


def pose_std(result):
    """Standard deviations (m, rad) in pose order [x, y, z, roll, pitch, yaw] of a result's
    covariance (which is in the Pose3 tangent order [omega, v])."""
    from cablepose.io.estimates import pose_std as _pose_std

    return _pose_std(result)
