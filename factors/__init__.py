"""Custom GTSAM factors for UACDPR measurements (installed as ``cablepose.factors``)."""

from .calibration_factors import (
    CalibratedMeasurementFactor,
    calibration_indices,
    calibration_prior_factor,
    calibration_sample_factor,
    covariance_to_solver_tangent,
    full_calibration,
    mounting_chart_jacobian,
)
from .physics_factors import DynamicsFactor, StaticsFactor
from .tension_factors import TensionFactor
from .measurement_factors import (
    ATTITUDE_ANGLES,
    AttitudeFactor,
    CableLengthFactor,
    InvalidGeometryError,
    PoseMeasurementFactor,
    SwivelAngleFactor,
    robot_noise_model,
    sample_factor,
)

__all__ = [
    "ATTITUDE_ANGLES",
    "AttitudeFactor",
    "CalibratedMeasurementFactor",
    "DynamicsFactor",
    "CableLengthFactor",
    "InvalidGeometryError",
    "PoseMeasurementFactor",
    "StaticsFactor",
    "SwivelAngleFactor",
    "TensionFactor",
    "calibration_indices",
    "calibration_prior_factor",
    "calibration_sample_factor",
    "covariance_to_solver_tangent",
    "full_calibration",
    "mounting_chart_jacobian",
    "robot_noise_model",
    "sample_factor",
]
