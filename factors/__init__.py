"""Custom GTSAM factors for UACDPR measurements (installed as ``cablepose.factors``)."""

from .measurement_factors import (
    ATTITUDE_ANGLES,
    AttitudeFactor,
    CableLengthFactor,
    InvalidGeometryError,
    PoseMeasurementFactor,
    SwivelAngleFactor,
)

__all__ = [
    "ATTITUDE_ANGLES",
    "AttitudeFactor",
    "CableLengthFactor",
    "InvalidGeometryError",
    "PoseMeasurementFactor",
    "SwivelAngleFactor",
]
