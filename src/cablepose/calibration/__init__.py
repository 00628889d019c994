"""Self-calibration of the sensors: offsets, AHRS mounting rotation, stream latencies, winch
scales (issue 9). See :mod:`cablepose.calibration.params` for the parameters,
:mod:`cablepose.calibration.solver` for the joint estimator and
:mod:`cablepose.calibration.selfcal` for :func:`self_calibrate`, the validated, staged entry
point the pipeline calls (issue 18)."""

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
from cablepose.calibration.selfcal import (
    SELF_CALIBRATION_GROUPS,
    GroupReport,
    SelfCalibration,
    default_self_calibration,
    self_calibrate,
)
from cablepose.calibration.solver import CalibrationResult, calibrate, calibration_crb
from cablepose.calibration.startup import startup_calibration

__all__ = [
    "Calibration",
    "CalibrationResult",
    "DEFAULT_GROUPS",
    "GROUPS",
    "GroupReport",
    "SELF_CALIBRATION_GROUPS",
    "SelfCalibration",
    "apply_calibration",
    "calibrate",
    "calibration_crb",
    "default_prior",
    "miscalibrated_measurements",
    "parameter_names",
    "parse_groups",
    "prior_from_robot_file",
    "read_calibration",
    "default_self_calibration",
    "self_calibrate",
    "startup_calibration",
    "write_calibration",
]
