"""The error types of cablepose: the lowest layer (imports nothing from the package).

Every error that bad *input* causes (an option, a file, a log, a robot, a configuration, a
calibration file, an output path) is an :class:`InputError`; the command line maps exactly
these to exit code 2. Any other exception is a bug (exit code 4, "internal error, please
report"). :class:`InputError` subclasses :class:`ValueError` so that callers of the Python
API can keep catching ``ValueError``.
"""

from __future__ import annotations

__all__ = [
    "InputError",
    "OptionError",
    "ConfigError",
    "RobotFileError",
    "LogFormatError",
    "CalibrationFileError",
    "ErrorConfigError",
    "OutputPathError",
    "NothingSolved",
]


class InputError(ValueError):
    """Bad input, raised on purpose by the input layer; the message names the file, field,
    line or sample and, where it can, the fix (exit code 2)."""


class OptionError(InputError):
    """An option value is invalid (command-line flag or API keyword)."""


class ConfigError(InputError):
    """A run-configuration file or an option value is invalid."""


class RobotFileError(InputError):
    """A robot file is missing a field or holds an invalid value."""


class LogFormatError(InputError):
    """A log or table file is malformed; the message names the file, line/row and column."""


class CalibrationFileError(InputError):
    """A calibration file is malformed; the message names the file, table and key."""


class ErrorConfigError(InputError):
    """An error-model configuration is invalid; the message names the file, entry and key."""


class OutputPathError(InputError):
    """An output path that cannot be written, or that would overwrite an input (checked
    before any work is done)."""


class NothingSolved(RuntimeError):
    """No row of a run has a pose (exit code 3)."""
