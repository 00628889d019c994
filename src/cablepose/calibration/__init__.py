"""Self-calibration of the sensors: offsets, AHRS mounting rotation, stream latencies, winch
scales (issue 9). See :mod:`cablepose.calibration.params` for the parameters and
:mod:`cablepose.calibration.solver` for the estimator."""

from cablepose.calibration.files import read_calibration, write_calibration
from cablepose.calibration.model import apply_calibration, miscalibrated_measurements
from cablepose.calibration.params import (
    DEFAULT_GROUPS,
    GROUPS,
    Calibration,
    default_prior,
    parameter_names,
    parse_groups,
    prior_from_robot_file,
)
from cablepose.calibration.solver import CalibrationResult, calibrate, calibration_crb, startup_calibration

__all__ = [
    "Calibration",
    "CalibrationResult",
    "DEFAULT_GROUPS",
    "GROUPS",
    "apply_calibration",
    "calibrate",
    "calibration_crb",
    "default_prior",
    "miscalibrated_measurements",
    "parameter_names",
    "parse_groups",
    "prior_from_robot_file",
    "read_calibration",
    "startup_calibration",
    "write_calibration",
]
