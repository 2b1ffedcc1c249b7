"""Drive logs: recorder and reader (video, frames, per-step table)."""

from whydrive.drivelog.reader import DriveLog
from whydrive.drivelog.writer import DriveLogWriter

__all__ = ["DriveLog", "DriveLogWriter"]
