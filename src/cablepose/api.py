"""The Python entry point: the same pipeline as the command line, without argparse.

``cablepose.estimate(log, robot=None, mode="dk", **options)`` returns exactly the estimate
table ``cablepose estimate`` writes (same columns, statuses, flags, ``solved``), for a log path
or a :class:`cablepose.io.Log`. ``options`` are the command's options with underscores
(``sensors="li"``, ``k_sigma=3``, ``units="lengths=mm"``, ``log_format="irma_lab"``, ``lag=2``,
``max_std=(2, 5)``), checked by the same rules (:class:`cablepose.config.Config`); an unknown
name is a ``TypeError``, a bad value a ``ValueError`` (both :class:`~cablepose.errors.OptionError`).
:func:`estimate_result` also gives the note, the seconds, the calibration and the warnings.

Result objects of the solvers become tables with :func:`to_frame` (raw solver statuses: the
final statuses and flags are the pipeline's); :func:`pose_std` gives the standard deviations
in pose order [x, y, z, roll, pitch, yaw] (the covariances are in the Pose3 tangent order
[omega, v]).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from cablepose.config import OPTION_SECTION, OUTPUT_OPTIONS, Config
from cablepose.io.estimates import pose_std as _pose_std
from cablepose.io.logs import Log
from cablepose.models.robot import Robot, load_robot
from cablepose.pipeline import Estimate, Progress, check_calibration_out, check_inputs, read_input_log, run
from cablepose.results import one_row_result, result_mode
from cablepose.smoothing.user_factors import pose_key, twist_key

__all__ = ["estimate", "estimate_result", "estimate_options", "to_frame", "pose_std", "API_OPTIONS", "pose_key",
           "twist_key"]

#: the options of :func:`estimate` (the command's, without the output files)
API_OPTIONS = tuple(k for k in OPTION_SECTION if k not in OUTPUT_OPTIONS)


def estimate_options(**options) -> Config:
    """The run configuration of :func:`estimate`'s keywords (defaults, ``options`` applied and
    checked); progress bars off unless ``quiet=False``."""
    options.setdefault("quiet", True)
    return Config.from_mapping(options, where="estimate()", allowed=API_OPTIONS)


def _inputs(log, robot, config: Config) -> tuple[Log, Robot]:
    if isinstance(robot, Robot):
        rob = robot
    else:
        rob = load_robot(robot if robot is not None else config.input.robot)
    check_inputs(config)
    check_calibration_out(config, [] if isinstance(log, Log) else [log])
    if not isinstance(log, Log):
        log = read_input_log(Path(log), rob, config)
    return log, rob


def estimate_result(log, robot=None, mode: str = "dk", *, progress: Progress | None = None, extra_factors=None,
                    **options) -> Estimate:
    """As :func:`estimate`, the whole :class:`~cablepose.pipeline.Estimate` (table, note,
    seconds, calibration, warnings, the engine that ran). ``progress(message)`` gets one line per
    stage."""
    config = estimate_options(mode=mode, **options)
    lg, rob = _inputs(log, robot, config)
    return run(lg, rob, config, progress=progress, extra_factors=extra_factors)


def estimate(log, robot=None, mode: str = "dk", *, extra_factors=None, **options) -> pd.DataFrame:
    """Estimate every sample of ``log`` (a path, or a :class:`cablepose.io.Log`); returns the
    estimate table as a pandas DataFrame, the same as ``cablepose estimate LOG --out ...``
    writes. ``robot``: a :class:`cablepose.models.robot.Robot`, a robot TOML path, or None (the
    shipped prototype). ``engine="compiled"`` (default) or ``"gtsam"``: what solves the mode's
    graph. ``extra_factors`` (modes smooth, window): the user's own ``gtsam`` factors on the keys
    ``cablepose.pose_key(k)`` / ``cablepose.twist_key(k)`` of row k (docs/graph.md)."""
    return estimate_result(log, robot, mode, extra_factors=extra_factors, **options).frame


def to_frame(result, robot, t=None, mode: str | None = None) -> pd.DataFrame:
    """The table of a solver result (``solve_trajectory``, ``solve_batch``, ``smooth_trajectory``,
    ``run_window``, or one ``solve_sample`` result) with the solver's own statuses. ``t``
    defaults to the row index; ``mode`` to the kind of result (``run_window`` results say so)."""
    from cablepose.io.estimates import result_frame

    X = np.asarray(result.xyz_rpy, dtype=float)
    if X.ndim == 1:
        result = one_row_result(result)
    n = len(result.status)
    t = np.arange(n, dtype=float) if t is None else t
    return result_frame(robot, t, result, mode or result_mode(result))


def pose_std(result) -> np.ndarray:
    """Standard deviations (m, rad) in pose order [x, y, z, roll, pitch, yaw] of a result's
    covariance (which is in the Pose3 tangent order [omega, v])."""
    return _pose_std(result)
