"""The flight stack's exception classes (user errors carry a one-line message)."""


class FlightstackError(Exception):
    """Base class: an expected failure with a one-line, user-facing message."""
