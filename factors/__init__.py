"""Custom GTSAM factors for UACDPR measurements (installed as ``cablepose.factors``)."""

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
    "CableLengthFactor",
    "InvalidGeometryError",
    "PoseMeasurementFactor",
    "SwivelAngleFactor",
    "robot_noise_model",
    "sample_factor",
]
