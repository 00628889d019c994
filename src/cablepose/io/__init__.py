"""Reading logs and writing estimate tables (SI units, the log contract of the README)."""

from cablepose.io.logs import (
    Log,
    LogFormatError,
    log_frame,
    read_log,
    read_table,
    require_sensors,
    write_log,
    write_table,
)

__all__ = ["Log", "LogFormatError", "log_frame", "read_log", "read_table", "require_sensors", "write_log", "write_table"]
