"""The runlog package's exception classes."""


class RunlogError(Exception):
    """Base class of every error raised by runlog (one-line, user-facing message)."""


class SchemaError(RunlogError):
    """A Message dataclass uses a type hint that has no JSON schema mapping."""


class TopicError(RunlogError):
    """A topic is not registered, or is written with a different message type."""


class LoggerClosedError(RunlogError):
    """A message was written after the logger was closed."""


class LogReadError(RunlogError):
    """A log file is missing, empty or not an MCAP file (names the file)."""
