"""Package error hierarchy: everything drill_twin raises on purpose derives from DrillTwinError."""


class DrillTwinError(Exception):
    """Root of all errors raised deliberately by drill_twin."""


class ConfigError(DrillTwinError, ValueError):
    """A configuration key, value or file is invalid (the message names key, value and range)."""


class RecordingError(DrillTwinError):
    """An MCAP recording cannot be written or read as the contract requires."""


class AnalysisError(DrillTwinError):
    """A signal cannot be analysed (too short, wrong rate, missing topic...)."""


class CommandRejected(DrillTwinError):
    """A drive command was refused (non-finite, out of range, drive disabled or e-stopped)."""
